"""Pinned numbers: the KPIs of the four baselines and of two smoke training runs.

``python tests/pins/make_pins.py`` recomputes them and writes ``tests/pins/pins.json``;
``tests/test_pins.py`` recomputes them and compares. ``tests/pins/pins_fixed.json`` holds
the pins taken before random attack timing became the default: the same runs with
:data:`FIXED` (the paper's 50–70 % window, nominal training magnitudes, no held-out
scenarios) must still reproduce them (``make_pins.py --fixed`` would rewrite them). Regenerate the file only when a
change alters results by design, and say why in the commit message.

What is pinned (all in-process, one torch thread):

* ``baseline/<controller>``: ``controller=<c> algo=none eval.episodes=2`` on every
  evaluation scenario: every KPI of every ``kpis.csv`` row except the wall-clock ones
  (``step_time_max_ms``, ``train_time_s``, ``cpu_pct``), plus the sum of the true output
  ``y`` of each scenario (a trajectory checksum);
* ``train/<controller>_<algo>``: ``debug=smoke`` training of RL-PID/PPO and RL-MPC/DDPG
  (seed 0) in the paper's literal setup (``experiment=paper_literal``, :func:`literal`): the sum of every parameter of the saved deterministic policy, the non-timing
  training curves, and the evaluation KPIs of that policy.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

PINS = Path(__file__).with_name("pins.json")
PINS_FIXED = Path(__file__).with_name("pins_fixed.json")
FIXED = ("attack.timing=fixed", "train.magnitudes=nominal", "eval.heldout=[]")
"""The overrides that give back the behaviour before random timing and held-out scenarios."""
BASELINES = ("pid", "mpc", "adaptive", "koopman")
TRAINED = (("pid", "ppo"), ("mpc", "ddpg"))
WALL_CLOCK = {
    "step_time_max_ms",
    "step_time_mean_ms",
    "step_time_p99_ms",
    "train_time_s",
    "train_cpu_s",
    "cpu_pct",
}
CURVE_SKIP = ("per_s", "time", "cpu")  # curve names containing these are wall-clock


def _rows(ev) -> dict[str, dict[str, float]]:
    out = {}
    for row in ev.rows:
        out[row["scenario"]] = {
            k: float(v) for k, v in row.items() if k != "scenario" and k not in WALL_CLOCK
        }
    for res in ev.scenarios:
        out[res.scenario]["sum_y"] = float(np.sum(res.arrays["y"]))
    return out


def literal(algo: str) -> list[str]:
    """The paper's literal learning setup (the pins predate the learning options)."""
    extra = ["algo.obs_norm=stored"] if algo == "ddpg" else []
    return ["experiment=paper_literal", "eval.episodes=2", "algo.critic=actor_obs", *extra]


def baseline_pins(controller: str, extra: tuple[str, ...] = ()) -> dict:
    from cps_bench.config import load
    from cps_bench.envs.draws import seed_everything
    from cps_bench.evaluate import evaluate

    cfg = load([f"controller={controller}", "algo=none", "eval.episodes=2", *extra])
    seed_everything(cfg.seed)
    return _rows(evaluate(cfg))


def train_pins(controller: str, algo: str, extra: tuple[str, ...] = ()) -> dict:
    from cps_bench.config import load
    from cps_bench.envs.draws import seed_everything
    from cps_bench.evaluate import evaluate
    from cps_bench.training import train

    cfg = load([f"controller={controller}", f"algo={algo}", "debug=smoke", *literal(algo), *extra])
    seed_everything(cfg.seed)
    with tempfile.TemporaryDirectory() as tmp:
        res = train(cfg, job_dir=Path(tmp))
    params = {k: float(v.double().sum()) for k, v in res.policy.state_dict().items()}
    curves = {
        k: [[int(f), float(v)] for f, v in pts]
        for k, pts in res.curves.items()
        if not any(s in k for s in CURVE_SKIP)
    }
    with torch.no_grad():
        ev = evaluate(cfg, policy=res.policy, norm_state=res.norm_state)
    return {
        "frames": res.frames,
        "params": params,
        "norm": {k: float(v.double().sum()) for k, v in res.norm_state.items()},
        "curves": curves,
        "kpis": _rows(ev),
    }


def compute(extra: tuple[str, ...] = ()) -> dict:
    torch.set_num_threads(1)
    pins: dict = {}
    for c in BASELINES:
        pins[f"baseline/{c}"] = baseline_pins(c, extra)
    for c, a in TRAINED:
        pins[f"train/{c}_{a}"] = train_pins(c, a, extra)
    return pins


if __name__ == "__main__":
    fixed = "--fixed" in sys.argv[1:]
    args = [a for a in sys.argv[1:] if a != "--fixed"]
    out = Path(args[0]) if args else PINS_FIXED if fixed else PINS
    out.write_text(json.dumps(compute(FIXED if fixed else ()), indent=1, sort_keys=True) + "\n")
    print(f"wrote {out}")
