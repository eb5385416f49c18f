"""Does ``detector.response=isolate`` name the attacked channel, and does it pay?

The fixed MPC (``controller=mpc algo=none``) with a calibrated residual detector (``chi2``
or ``cusum``; threshold and σ calibrated once, :func:`cps_bench.evaluation.detection.calibrate`: the
response plays no part in the calibration) on the nominal sensor attacks (``fdi``, ``drift``,
``noise``, ``dos``) and the same on the input (``*_act``), under the responses ``none``,
``model`` and ``isolate``, on the same evaluation episodes (one random stream per component).

Reported per detector, scenario and response: ``det_rate``; with ``isolate`` the isolation
KPIs (:func:`cps_bench.evaluation.kpi_detection.isolation_kpis`: ``iso_decided``, ``iso_acc`` against the
attacked channel); the MSE of the true tracking error relative to the same scenario without
a response (``none``) with its 95 % bootstrap CI over episodes (paired). The benchmark's targets:
``isolate`` never worse than no response by more than 5 % MSE, isolation accuracy >= 90 %.

    .venv/bin/python benchmarks/isolation.py --episodes 16 --out benchmarks/results/isolation.json
"""

from __future__ import annotations

import argparse
import json
import platform
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from cps_bench.config.schema import load
from cps_bench.envs.isolation import ACTUATOR, SENSOR
from cps_bench.evaluation.detection import calibrate
from cps_bench.evaluation.evaluate import run_scenario
from cps_bench.evaluation.kpi_detection import isolation_kpis

SCENARIOS = ("fdi", "drift", "noise", "dos", "fdi_act", "drift_act", "noise_act", "dos_act")
RESPONSES = ("none", "model", "isolate")
N_BOOT = 2000


def episode_mse(res) -> np.ndarray:
    e = res.arrays["r"] - res.arrays["y"]
    return (e.astype(np.float64) ** 2).mean(axis=1)


def measure(detector: str, episodes: int, seed: int, calib: int) -> list[dict]:
    cfg = load(
        ["controller=mpc", "algo=none", f"detector={detector}", f"detector.calib_episodes={calib}",
         f"eval.episodes={episodes}", f"seed={seed}"]
    )  # fmt: skip
    cal = calibrate(cfg)
    cfg = cal.apply(cfg)
    s = cfg.seed + cfg.eval.seed_offset
    idx = np.random.default_rng(0).integers(0, episodes, size=(N_BOOT, episodes))
    rows = []
    for scenario in SCENARIOS:
        truth = ACTUATOR if scenario.endswith("_act") else SENSOR
        base = None
        for response in RESPONSES:
            c = replace(cfg, detector=replace(cfg.detector, response=response))
            res = run_scenario(c, scenario, policy=None, norm_state=None, seed=s)
            mse = episode_mse(res)
            base = mse if base is None else base
            boot = mse[idx].mean(1) / base[idx].mean(1) - 1.0
            r = {
                "detector": detector,
                "scenario": scenario,
                "response": response,
                "threshold": cal.threshold,
                "det_rate": res.detection["det_rate"],
                "mse": float(mse.mean()),
                "mse_vs_none": float(mse.mean() / base.mean() - 1.0),
                "mse_vs_none_lo": float(np.quantile(boot, 0.025)),
                "mse_vs_none_hi": float(np.quantile(boot, 0.975)),
            }
            if response == "isolate":
                r.update(isolation_kpis(res.arrays["hypothesis"], res.arrays["attack"] > 0, truth))
            rows.append(r)
            iso = (
                f"  decided {r['iso_decided']:.2f} acc {r['iso_acc']:.2f}"
                if response == "isolate"
                else ""
            )
            print(
                f"{detector:<6} {scenario:<10} {response:<8} det {r['det_rate']:.2f}  MSE "
                f"{r['mse_vs_none']:+.0%} [{r['mse_vs_none_lo']:+.0%}, {r['mse_vs_none_hi']:+.0%}]"
                f"{iso}",
                flush=True,
            )
    return rows


def main() -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--calib-episodes", type=int, default=64)
    ap.add_argument("--detectors", nargs="+", default=["chi2", "cusum"])
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows = [
        r for d in args.detectors for r in measure(d, args.episodes, args.seed, args.calib_episodes)
    ]
    out = {
        "benchmark": "isolation",
        "python": platform.python_version(),
        "episodes": args.episodes,
        "seed": args.seed,
        "calib_episodes": args.calib_episodes,
        "rows": rows,
    }
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=2) + "\n")
    return out


if __name__ == "__main__":
    main()
