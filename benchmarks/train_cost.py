"""What one training frame costs: RL-PID against RL-MPC, side by side, interleaved.

Claim (v) of the report ("RL-PID trains faster than RL-MPC") has two parts. Sample
efficiency (frames until the training return covers 90 % of its rise) is deterministic and
decided by the study. The cost of a frame is a time, and a time measured on a shared
machine beside other jobs is not evidence: this benchmark measures it where timing is
controlled, one training at a time on one torch thread, the configurations interleaved
(repeat ``i`` runs every configuration once, in turn) so a change in the machine's speed
hits all of them alike. Per configuration: the median over repeats of the CPU seconds and
wall seconds per 1,000 frames of a whole ``train`` call (env steps, controller, updates;
after one untimed warm-up run of each configuration);
per algorithm: the median of the per-repeat ratios RL-MPC / RL-PID.

    .venv/bin/python benchmarks/train_cost.py --repeats 5 --frames 48000 \\
        --out benchmarks/results/train_cost.json
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
import time
from pathlib import Path

import torch

from cps_bench.agents.training import train
from cps_bench.config.schema import load

CONTROLLERS = ("pid", "mpc")


def one_run(controller: str, algo: str, frames: int, seed: int) -> tuple[float, float]:
    """``(CPU s, wall s)`` of one training of ``frames`` frames."""
    cfg = load(
        [
            f"controller={controller}",
            f"algo={algo}",
            f"train.total_frames={frames}",
            f"seed={seed}",
            "train.progress=false",
        ]  # fmt: skip
    )
    with tempfile.TemporaryDirectory() as tmp:
        c0, w0 = time.process_time(), time.perf_counter()
        train(cfg, job_dir=Path(tmp))
        return time.process_time() - c0, time.perf_counter() - w0


def main() -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--frames", type=int, default=48_000)
    ap.add_argument("--algos", nargs="+", default=["ppo", "ddpg"])
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    runs = {(c, a): [] for a in args.algos for c in CONTROLLERS}
    for a in args.algos:  # warm-up, not timed: imports, allocator, first compilations
        for c in CONTROLLERS:
            one_run(c, a, 2 * load([f"algo={a}"]).algo.frames_per_batch, seed=0)
    for i in range(args.repeats):  # interleaved: every configuration once per repeat
        for a in args.algos:
            for c in CONTROLLERS:
                cpu, wall = one_run(c, a, args.frames, seed=i)
                runs[(c, a)].append((cpu, wall))
                print(f"repeat {i}: {c}/{a} {cpu:.2f} CPU s, {wall:.2f} s", flush=True)
    per_k = 1000.0 / args.frames
    rows = []
    for a in args.algos:
        ratios = [m[0] / p[0] for p, m in zip(runs[("pid", a)], runs[("mpc", a)])]
        row = {"algo": a, "mpc_over_pid_cpu_median": statistics.median(ratios),
               "mpc_over_pid_cpu": ratios}  # fmt: skip
        for c in CONTROLLERS:
            ts = runs[(c, a)]
            row[f"{c}_cpu_s_per_kframe"] = statistics.median(t[0] for t in ts) * per_k
            row[f"{c}_wall_s_per_kframe"] = statistics.median(t[1] for t in ts) * per_k
            row[f"{c}_cpu_s"] = [t[0] for t in ts]
        rows.append(row)
        print(
            f"{a}: RL-PID {row['pid_cpu_s_per_kframe']:.3f} CPU s / 1k frames, RL-MPC "
            f"{row['mpc_cpu_s_per_kframe']:.3f}; RL-MPC / RL-PID {row['mpc_over_pid_cpu_median']:.2f}x "
            f"(per repeat {min(ratios):.2f}-{max(ratios):.2f})"
        )
    out = {
        "benchmark": "train_cost",
        "frames": args.frames,
        "repeats": args.repeats,
        "threads": 1,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "rows": rows,
    }
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=2) + "\n")
    return out


if __name__ == "__main__":
    main()
