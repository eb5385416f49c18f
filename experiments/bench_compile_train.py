"""Training time of a seed set with the env's step eager and compiled ahead of time.

``train.compile_env=true`` compiles the training env's step (``cps_bench.envs.aot``; the
trace and the compile happen at the first step, so they are inside the timed call). Both
sides train the same seed set (``train_seeds``, as the sweep trains a configuration: RL-PID,
the default hyper-parameters, ``--frames`` per seed) in this process, alternating which goes
first, one torch thread; CPU and wall seconds around the whole call, medians over
``--repeats``. The two sides' ``policy.pt`` files must hold the same tensors (``identical``;
the script exits non-zero if not). Where the compile pays back is a matter of frames: it
costs seconds once, and saves a fraction of a millisecond a step.

    python experiments/bench_compile_train.py --frames 24000 --out experiments/results/bench_compile_train.json
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from cps_bench.config import load
from cps_bench.training import train_seeds

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.bench_common import medians, seed_train_main, timed  # noqa: E402
from experiments.bench_env_train import same_policies  # noqa: E402


def bench(algo: str, frames: int, seeds: list[int], repeats: int) -> dict:
    times: dict[str, list[tuple[float, float]]] = {"eager": [], "compiled": []}
    identical = True
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(repeats):
            sides = [("eager", False), ("compiled", True)]
            for name, on in sides if rep % 2 == 0 else sides[::-1]:
                cfg = load(["controller=pid", f"algo={algo}", f"train.total_frames={frames}"])
                cfg.train.progress, cfg.train.compile_env = False, on
                root = Path(tmp) / f"r{rep}_{name}"
                dirs = [root / f"seed_{s}" for s in seeds]
                times[name].append(timed(lambda c=cfg, d=dirs: train_seeds(c, seeds, d)))
                print(f"  {algo} rep {rep} {name}: cpu {times[name][-1][0]:.1f} s", flush=True)
            identical &= same_policies(
                Path(tmp) / f"r{rep}_eager", Path(tmp) / f"r{rep}_compiled", seeds
            )
    med = medians(times)
    return {
        "algo": algo,
        "controller": "pid",
        "frames_per_seed": frames,
        **med,
        "compiled_over_eager_wall": med["compiled"]["wall_s"] / med["eager"]["wall_s"],
        "identical": identical,
    }


def main() -> None:
    out = seed_train_main(__doc__, bench, repeats=1)
    if not all(r["identical"] for r in out["results"]):
        print("the two sides trained different policies", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()
