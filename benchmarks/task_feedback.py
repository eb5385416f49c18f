"""How much feedback the task needs where attacks come: the cost of freezing the input.

A controller that stops listening during an attack window holds its input there. This
benchmark measures what that costs in episodes *without* an attack: the fixed MPC (the
fixed start of RL-MPC) with its input held over windows drawn exactly like the attack
windows (the actuator DoS scenario ``dos_act``: the input of step ``k_a`` is held until
``k_b``) against the same closed loop on the same draws (``none``: same plant, reference,
load and window draws, one random stream per component). On a task where nothing needs
feedback mid-episode, freezing is free and a clock can win the benchmark; the default task
is built so that it is not (target: at least +50 % MSE).

Reported per plant and task (``default``; ``literal`` = ``experiment=paper_literal``'s
task: one setpoint step, no load, fixed window): the MSE of the true tracking error of both,
the relative cost ``mse_freeze / mse_none - 1`` and its 95 % bootstrap CI over episodes
(paired: the same episode in both).

    .venv/bin/python benchmarks/task_feedback.py --episodes 32 \\
        --out benchmarks/results/task_feedback.json
"""

from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path

import numpy as np
import torch

from cps_bench.config.schema import load
from cps_bench.evaluation.evaluate import run_scenario

TASKS = {
    "default": [],
    "literal": ["disturbance=none", "episode.reference=paper", "attack.timing=fixed"],
}
N_BOOT = 2000


def episode_mse(res) -> np.ndarray:
    e = res.arrays["r"] - res.arrays["y"]
    return (e.astype(np.float64) ** 2).mean(axis=1)


def freeze_cost(plant: str, task: str, episodes: int, seed: int) -> dict:
    cfg = load(
        [
            f"plant={plant}",
            "controller=mpc",
            "algo=none",
            f"eval.episodes={episodes}",
            f"seed={seed}",
            *TASKS[task],
        ]  # fmt: skip
    )
    s = cfg.seed + cfg.eval.seed_offset
    none = episode_mse(run_scenario(cfg, "none", policy=None, norm_state=None, seed=s))
    frozen = episode_mse(run_scenario(cfg, "dos_act", policy=None, norm_state=None, seed=s))
    rng = np.random.default_rng(0)
    idx = rng.integers(0, episodes, size=(N_BOOT, episodes))
    boot = frozen[idx].mean(1) / none[idx].mean(1) - 1.0
    return {
        "plant": plant,
        "task": task,
        "episodes": episodes,
        "seed": seed,
        "mse_none": float(none.mean()),
        "mse_freeze": float(frozen.mean()),
        "rel_cost": float(frozen.mean() / none.mean() - 1.0),
        "rel_cost_lo": float(np.quantile(boot, 0.025)),
        "rel_cost_hi": float(np.quantile(boot, 0.975)),
    }


def main() -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plants", nargs="+", default=["lpv", "second_order", "tank"])
    ap.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows = []
    print(f"{'plant':<13} {'task':<8} {'mse none':>9} {'mse frozen':>11} {'cost [95 % CI]':>26}")
    for plant in args.plants:
        for task in args.tasks:
            r = freeze_cost(plant, task, args.episodes, args.seed)
            rows.append(r)
            ci = f"{r['rel_cost']:+.0%} [{r['rel_cost_lo']:+.0%}, {r['rel_cost_hi']:+.0%}]"
            print(f"{plant:<13} {task:<8} {r['mse_none']:>9.4g} {r['mse_freeze']:>11.4g} {ci:>26}")
    out = {"benchmark": "task_feedback", "python": platform.python_version(), "rows": rows}
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=2) + "\n")
    return out


if __name__ == "__main__":
    main()
