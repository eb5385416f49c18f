"""The fixed baselines on every registered plant: the evaluation suite's MSE and ReI per seed.

Every baseline (fixed PID with manual and with SIMC gains, fixed MPC, adaptive, Koopman) is
evaluated with the default configuration (lossy channel, random attack timing, 16 episodes
of each of the 13 scenarios) on ``plant=<name>`` for each seed; the script prints the mean
over seeds of ``all.mse``, ``all_heldout.mse`` and ``all.rei`` and writes every row to
``experiments/results/plant_baselines.json``.

    python experiments/plant_baselines.py [--seeds 0 1 2] [--plants lpv tank]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from cps_bench.config.registry import PLANTS
from cps_bench.config.schema import load
from cps_bench.evaluation.evaluate import evaluate

BASELINES = {
    "pid": ["controller=pid"],
    "pid_simc": ["controller=pid", "controller.tuning=simc"],
    "mpc": ["controller=mpc"],
    "adaptive": ["controller=adaptive"],
    "koopman": ["controller=koopman"],
}
OUT = Path(__file__).resolve().parent / "results" / "plant_baselines.json"


def row_of(ev, name: str) -> dict:
    return next(r for r in ev.rows if r["scenario"] == name)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--plants", nargs="+", default=list(PLANTS.names()))
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows = []
    for plant in args.plants:
        for name, over in BASELINES.items():
            for seed in args.seeds:
                t0 = time.perf_counter()
                with torch.no_grad():
                    ev = evaluate(load([f"plant={plant}", *over, f"seed={seed}"]))
                a, h = row_of(ev, "all"), row_of(ev, "all_heldout")
                rows.append({"plant": plant, "baseline": name, "seed": seed, "mse": a["mse"],
                             "mse_heldout": h["mse"], "rei": a["rei"]})  # fmt: skip
                print(f"{plant:13s} {name:9s} s{seed}  all.mse {a['mse']:.4f}  "
                      f"all_heldout.mse {h['mse']:.4f}  all.rei {a['rei']:.3f}  "
                      f"({time.perf_counter() - t0:.0f} s)", flush=True)  # fmt: skip
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps({"seeds": args.seeds, "rows": rows}, indent=1) + "\n")
    print("\nmean over seeds:  plant / baseline: all.mse, all_heldout.mse, all.rei")
    for plant in args.plants:
        for name in BASELINES:
            sel = [r for r in rows if r["plant"] == plant and r["baseline"] == name]
            m = {k: float(np.mean([r[k] for r in sel])) for k in ("mse", "mse_heldout", "rei")}
            print(f"| {plant} | {name} | {m['mse']:.4f} | {m['mse_heldout']:.4f} | "
                  f"{m['rei']:.3f} |")  # fmt: skip
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
