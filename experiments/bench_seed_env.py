"""The training env of a seed set: one grouped env of ``seeds x train.num_envs`` episodes against one env per seed.

Steps ``step_and_maybe_reset`` with the zero action, side by side in the same process
(interleaved, the order alternating per repeat): ``separate`` steps ``--seeds`` training
envs of ``train.num_envs`` episodes each (``make_train_env(cfg with seed=s)``), ``grouped``
one ``make_train_env(cfg, seeds=...)``; both do the same work (the grouped env's group k
is seed k's env bit for bit, ``tests/envs/test_seed_groups.py``). Reports the CPU time
(``time.process_time``, one torch thread) per step of all seeds, medians over
``--repeats``; ``speedup`` is separate / grouped.

    python experiments/bench_seed_env.py --out experiments/results/bench_seed_env.json
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from dataclasses import replace
from pathlib import Path

import torch

from cps_bench.config import load
from cps_bench.training import make_train_env

CASES = {"pid": ["controller=pid", "algo=ppo"], "mpc": ["controller=mpc", "algo=ddpg"]}


@torch.no_grad()
def steps_cpu(envs, steps: int) -> float:
    """CPU seconds of ``steps`` zero-action steps of every env in ``envs`` (after a reset)."""
    tds = [env.reset() for env in envs]
    zeros = [torch.zeros(env.action_spec.shape) for env in envs]
    c0 = time.process_time()
    for _ in range(steps):
        for i, env in enumerate(envs):
            tds[i].set("action", zeros[i])
            _, tds[i] = env.step_and_maybe_reset(tds[i])
    return time.process_time() - c0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    seeds = list(range(args.seeds))
    results = {}
    print(
        f"{'case':<6} {'separate ms':>12} {'grouped ms':>11} {'speedup':>8}  (per step, all seeds)"
    )
    for name in args.cases.split(","):
        cfg = load(CASES[name])
        envs = {
            "separate": [make_train_env(replace(cfg, seed=s)) for s in seeds],
            "grouped": [make_train_env(cfg, seeds=seeds)],
        }
        times: dict[str, list[float]] = {k: [] for k in envs}
        for rep in range(args.repeats):
            for k in envs if rep % 2 == 0 else reversed(list(envs)):
                times[k].append(steps_cpu(envs[k], args.steps) / args.steps * 1e3)
        med = {k: statistics.median(v) for k, v in times.items()}
        results[name] = {
            "separate_ms_per_step": med["separate"],
            "grouped_ms_per_step": med["grouped"],
            "speedup_cpu": med["separate"] / med["grouped"],
            "episodes": {"per_seed": cfg.train.num_envs, "seeds": args.seeds},
            "ms_per_step": times,
        }
        r = results[name]
        print(
            f"{name:<6} {r['separate_ms_per_step']:>12.3f} {r['grouped_ms_per_step']:>11.3f} "
            f"{r['speedup_cpu']:>8.2f}",
            flush=True,
        )
    if args.out is not None:
        meta = {
            "seeds": seeds,
            "steps": args.steps,
            "repeats": args.repeats,
            "torch": torch.__version__,
            "python": platform.python_version(),
        }
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"meta": meta, "results": results}, indent=2))
        print(f"saved {args.out}")


if __name__ == "__main__":
    main()
