"""Training CPU time of a seed set with the environment's shortcuts on (``fast``) and off.

``CPSEnv.shortcuts`` switches both of the environment's shortcuts, the fast step over the
standard chain and ``FastStepMDP`` (docs/model.md); off, every step goes through TorchRL's
transform step and ``_StepMDP``. Both sides train the same seed set (``train_seeds``, the
way the sweep trains a configuration: RL-PID, the default hyper-parameters, ``--frames`` per
seed) in this process, alternating which goes first, one torch thread. Each side is timed
around the whole call (CPU seconds of this process and wall seconds; medians over
``--repeats``), and the two sides' ``policy.pt`` files must hold the same tensors (the
shortcuts change no result): ``identical`` in the JSON, and the script exits non-zero if not.

    python experiments/bench_env_train.py --out experiments/results/bench_env_train.json
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import torch

from cps_bench.config import load
from cps_bench.envs.state import CPSEnv
from cps_bench.training import train_seeds

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.bench_common import medians, seed_train_main, timed, tree_diff  # noqa: E402


def run(cfg, seeds: list[int], root: Path, shortcuts: bool) -> tuple[float, float]:
    CPSEnv.shortcuts = shortcuts
    try:
        return timed(lambda: train_seeds(cfg, seeds, [root / f"seed_{s}" for s in seeds]))
    finally:
        CPSEnv.shortcuts = True


def same_policies(a: Path, b: Path, seeds: list[int]) -> bool:
    for s in seeds:
        pa = torch.load(a / f"seed_{s}" / "policy.pt", weights_only=False)
        pb = torch.load(b / f"seed_{s}" / "policy.pt", weights_only=False)
        if tree_diff(pa, pb):
            return False
    return True


def bench(algo: str, frames: int, seeds: list[int], repeats: int) -> dict:
    cfg = load(["controller=pid", f"algo={algo}", f"train.total_frames={frames}"])
    cfg.train.progress = False
    times: dict[str, list[tuple[float, float]]] = {"fast": [], "transforms": []}
    identical = True
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(repeats):
            sides = [("fast", True), ("transforms", False)]
            for name, on in sides if rep % 2 == 0 else sides[::-1]:
                times[name].append(run(cfg, seeds, Path(tmp) / f"r{rep}_{name}", on))
                print(f"  {algo} rep {rep} {name}: cpu {times[name][-1][0]:.1f} s", flush=True)
            identical &= same_policies(
                Path(tmp) / f"r{rep}_fast", Path(tmp) / f"r{rep}_transforms", seeds
            )
    med = medians(times)
    return {
        "algo": algo,
        "controller": "pid",
        "frames_per_seed": frames,
        **med,
        "fast_over_transforms_cpu": med["fast"]["cpu_s"] / med["transforms"]["cpu_s"],
        "identical": identical,
    }


def main() -> None:
    out = seed_train_main(__doc__, bench, repeats=2)
    if not all(r["identical"] for r in out["results"]):
        print("the two sides trained different policies", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()
