"""Do the attacks that know the defender stay hidden, and do they hurt?

The fixed MPC (``controller=mpc algo=none``) with a calibrated residual detector
(``detector=cusum`` or ``chi2``, ``detector.response=model``, threshold and σ calibrated as a
run does, :func:`cps_bench.evaluation.detection.calibrate`) meets the held-out scenarios ``stealthy``
(sensor), ``stealthy_act`` (input) and ``covert`` (input with the sensor correction), each
beside its blind twin (the same bias without the knowledge: ``stealthy_knows=none``,
``covert_knows=none``) and the nominal FDI, on the evaluation episodes of ``seed``;
``stealthy_abrupt`` is the sensor attack whose bias leaves at once at the end of the window
(``stealthy_exit=0``).

Reported per detector and scenario: ``det_rate`` (episodes with an alarm onset inside the
window, the project's KPI), ``caught`` (an alarm onset from ``k_a`` to 3 s after ``k_b``: the
end of the window, where the bias leaves, included; on ``none`` the same drawn windows give
the chance of a false alarm there), the MSE of the true
tracking error over the episode relative to ``none`` (same episodes: one random stream per
component) and its 95 % bootstrap CI over episodes (paired). The benchmark's target for a
stealthy sensor attack: undetected in >= 90 % of the episodes while MSE >= 2x ``none``.

    .venv/bin/python benchmarks/stealthy_attacks.py --episodes 16 \\
        --out benchmarks/results/stealthy_attacks.json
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
from cps_bench.evaluation.detection import calibrate
from cps_bench.evaluation.evaluate import run_scenario
from cps_bench.evaluation.kpi_detection import onsets

# (row, scenario, attack fields replaced): the attacks that know the defender, their blind twins
ROWS = (
    ("none", "none", {}),
    ("fdi", "fdi", {}),
    ("stealthy", "stealthy", {}),
    ("stealthy_abrupt", "stealthy", {"stealthy_exit": 0.0}),
    ("stealthy_blind", "stealthy", {"stealthy_knows": "none"}),
    ("stealthy_act", "stealthy_act", {}),
    ("stealthy_act_blind", "stealthy_act", {"stealthy_knows": "none"}),
    ("covert", "covert", {}),
    ("covert_blind", "covert", {"covert_knows": "none"}),
)
N_BOOT = 2000


def episode_mse(res) -> np.ndarray:
    e = res.arrays["r"] - res.arrays["y"]
    return (e.astype(np.float64) ** 2).mean(axis=1)


POST = 3.0  # s after the window in which an alarm still counts as catching the attack


def caught(res, Ts: float) -> np.ndarray:
    """Per episode: an alarm onset in ``[k_a, k_b + POST / Ts)``, the episode's drawn window
    (drawn for ``none`` as well: the chance of a false alarm there is the baseline)."""
    on = onsets(res.arrays["alarm"] > 0)
    k = np.arange(on.shape[-1])[None, :]
    k_a, k_b = res.arrays["k_a"][:, None], res.arrays["k_b"][:, None]
    return (on & (k >= k_a) & (k < k_b + round(POST / Ts))).any(-1)


def measure(detector: str, episodes: int, seed: int, calib: int) -> list[dict]:
    cfg = load(
        ["controller=mpc", "algo=none", f"detector={detector}", "detector.response=model",
         f"detector.calib_episodes={calib}", f"eval.episodes={episodes}", f"seed={seed}"]
    )  # fmt: skip
    cal = calibrate(cfg)
    cfg = cal.apply(cfg)
    s = cfg.seed + cfg.eval.seed_offset
    base = None
    rows = []
    rng = np.random.default_rng(0)
    idx = rng.integers(0, episodes, size=(N_BOOT, episodes))
    for row, scenario, fields in ROWS:
        c = replace(cfg, attack=replace(cfg.attack, **fields))
        res = run_scenario(c, scenario, policy=None, norm_state=None, seed=s)
        mse = episode_mse(res)
        if base is None:
            base = mse
        boot = mse[idx].mean(1) / base[idx].mean(1)
        got = caught(res, cfg.plant.Ts)
        r = {
            "detector": detector,
            "row": row,
            "scenario": scenario,
            "fields": fields,
            "threshold": cal.threshold,
            "sigma": cal.sigma,
            "det_rate": res.detection["det_rate"],
            "caught": float(got.mean()),
            "undetected": float(1.0 - got.mean()),
            "mse": float(mse.mean()),
            "mse_ratio": float(mse.mean() / base.mean()),
            "mse_ratio_lo": float(np.quantile(boot, 0.025)),
            "mse_ratio_hi": float(np.quantile(boot, 0.975)),
        }
        rows.append(r)
        print(
            f"{detector:<6} {row:<19} det_rate {r['det_rate']:>5.2f}  caught {r['caught']:>5.2f}  "
            f"MSE x{r['mse_ratio']:.2f} [{r['mse_ratio_lo']:.2f}, {r['mse_ratio_hi']:.2f}]",
            flush=True,
        )
    return rows


def main() -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--calib-episodes", type=int, default=64)
    ap.add_argument("--detectors", nargs="+", default=["cusum", "chi2"])
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows = [
        r for d in args.detectors for r in measure(d, args.episodes, args.seed, args.calib_episodes)
    ]
    out = {
        "benchmark": "stealthy_attacks",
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
