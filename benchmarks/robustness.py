"""Robustness curves of the baselines: how fast does each one's MSE grow with the attack?

The fixed MPC (``controller=mpc``), the fixed PID (``controller=pid``) and the SIMC-tuned PID
(``controller=pid controller.tuning=simc``), all ``algo=none``, on the default benchmark and
its default suite, with the magnitude ladder ``eval.magnitudes`` (default 0.25, 0.5, 1, 2, 4
times each attack's nominal magnitude; docs/robustness.md): one :func:`evaluate_seeds` per
controller, the seeds side by side, every rung on the same evaluation draws as its nominal
scenario.

Reported, with the report's own code (:mod:`cps_bench.report.robustness`): per controller and
scenario the MSE and ReI at each rung (mean over seeds, 95 % bootstrap CI) and the magnitude
at which the MSE doubles over the controller's attack-free (``none``) MSE, interpolated on the
ladder ("beyond_ladder" when no rung doubles it).

    .venv/bin/python benchmarks/robustness.py --seeds 0 --out benchmarks/results/robustness.json
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import torch

from cps_bench.config.schema import load
from cps_bench.evaluation.evaluate import evaluate_seeds
from cps_bench.report.robustness import curve_rows, doubling_rows
from cps_bench.report.types import Configuration, Job

BASELINES = {
    "mpc": ["controller=mpc"],
    "pid": ["controller=pid"],
    "pid_simc": ["controller=pid", "controller.tuning=simc"],
}
LADDER = (0.25, 0.5, 1.0, 2.0, 4.0)


def measure(name: str, seeds: list[int], ladder, extra: list[str]) -> tuple[Configuration, float]:
    cfg = load(
        [*BASELINES[name], "algo=none", f"eval.magnitudes=[{','.join(f'{m:g}' for m in ladder)}]",
         *extra]
    )  # fmt: skip
    t0 = time.perf_counter()
    evs = evaluate_seeds(cfg, seeds)
    seconds = time.perf_counter() - t0
    conf = Configuration(name, "none", "")
    for s, ev in zip(seeds, evs, strict=True):
        kpis = {r["scenario"]: {k: v for k, v in r.items() if k != "scenario"} for r in ev.rows}
        conf.jobs.append(Job(Path(f"{name}/seed_{s}"), name, "none", "", s, kpis))
    return conf, seconds


def main() -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--controllers", nargs="+", default=list(BASELINES))
    ap.add_argument("--ladder", type=float, nargs="+", default=list(LADDER))
    ap.add_argument("--n-boot", type=int, default=2000)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument(
        "--override", dest="overrides", action="append", default=[],
        help="a config override, e.g. --override eval.episodes=4 (repeatable)",
    )  # fmt: skip
    args = ap.parse_args()
    torch.set_num_threads(1)
    configs, seconds = [], {}
    for name in args.controllers:
        conf, sec = measure(name, args.seeds, args.ladder, args.overrides)
        configs.append(conf)
        seconds[conf.label] = sec
        print(f"{conf.label}: {sec:.0f} s", flush=True)
    doubling = doubling_rows(configs)
    curves = curve_rows(configs, n_boot=args.n_boot)
    for r in doubling:
        m = r["doubling_magnitude"]
        print(
            f"{r['config']:<14} {r['scenario']:<11} MSE none {r['mse_none']:.4f}  doubles at "
            f"{m:.3g}x ({r['doubling']})",
            flush=True,
        )
    out = {
        "benchmark": "robustness",
        "python": platform.python_version(),
        "seeds": args.seeds,
        "ladder": args.ladder,
        "overrides": args.overrides,
        "eval_seconds": seconds,
        "doubling": doubling,
        "curves": curves,
    }
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=2) + "\n")
    return out


if __name__ == "__main__":
    main()
