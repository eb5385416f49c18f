"""Pinned numbers: the KPIs of the four baselines and of two smoke training runs.

``python tests/pins/make_pins.py`` recomputes them and writes ``tests/pins/pins.json`` (the
default benchmark and learning setup); ``python tests/pins/make_pins.py --literal`` writes
``tests/pins/pins_literal.json``, the same runs in the paper's literal setup
(``experiment=paper_literal``: the fixed 50-70 % window, the one reference step, no load,
the clock observed, the paper's learning formulation). ``tests/test_pins.py`` recomputes
both and compares. Regenerate a file only when a change alters results by design, and say
why in the commit message.

What is pinned (all in-process, one torch thread):

* ``baseline/<controller>``: ``controller=<c> algo=none eval.episodes=2`` on every
  evaluation scenario: every KPI of every ``kpis.csv`` row except the wall-clock ones
  (``step_time_max_ms``, ``train_time_s``, ``cpu_pct``), plus the sum of the true output
  ``y`` of each scenario (a trajectory checksum);
* ``train/<controller>_<algo>``: ``debug=smoke`` training of RL-PID/PPO and RL-MPC/DDPG
  (seed 0): the sum of every parameter of the saved deterministic policy, the non-timing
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
PINS_LITERAL = Path(__file__).with_name("pins_literal.json")
LITERAL = ("experiment=paper_literal",)
"""The paper's literal setup (task and learning), the overrides of ``pins_literal.json``."""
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


def literal_algo(algo: str) -> list[str]:
    """The algorithm keys of the literal setup (its grid sets them, not the experiment)."""
    extra = ["algo.obs_norm=stored"] if algo == "ddpg" else []
    return ["algo.critic=actor_obs", *extra]


def baseline_pins(controller: str, extra: tuple[str, ...] = ()) -> dict:
    from cps_bench.config.schema import load
    from cps_bench.envs.draws import seed_everything
    from cps_bench.evaluation.evaluate import evaluate

    cfg = load([f"controller={controller}", "algo=none", "eval.episodes=2", *extra])
    seed_everything(cfg.seed)
    return _rows(evaluate(cfg))


def train_pins(controller: str, algo: str, extra: tuple[str, ...] = ()) -> dict:
    from cps_bench.agents.training import train
    from cps_bench.config.schema import load
    from cps_bench.envs.draws import seed_everything
    from cps_bench.evaluation.evaluate import evaluate

    over = [f"controller={controller}", f"algo={algo}", "debug=smoke", "eval.episodes=2"]
    if "experiment=paper_literal" in extra:
        over += literal_algo(algo)
    cfg = load([*over, *extra])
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
    literal = "--literal" in sys.argv[1:]
    args = [a for a in sys.argv[1:] if a != "--literal"]
    out = Path(args[0]) if args else PINS_LITERAL if literal else PINS
    pins = compute(LITERAL if literal else ())
    out.write_text(json.dumps(pins, indent=1, sort_keys=True) + "\n")
    print(f"wrote {out}")
