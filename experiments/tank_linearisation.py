"""What the tank's linearisation costs: the MPC and the SIMC PID designed at one level, run at others.

On the ideal channel, without attack and with the nominal outlet (``plant.c_std=0``, so the
only model error is the linearisation), every controller tracks a reference held at one
level ``r`` for the whole episode; the script reports the steady-state error (mean of
``r - y`` over the last 5 s) and the MSE over the episode, for the model linearised at
``plant.h_op`` in {1.0, 1.5 (default), 2.0}. The MPC has no disturbance model: where the
linearised gain is wrong it settles off the reference; the PID's integral removes the offset,
its speed and damping change with the level instead.

    python experiments/tank_linearisation.py   # ~1 min; writes experiments/results/tank_linearisation.json
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from cps_bench.config.schema import load
from cps_bench.controllers.assembly import make_env

LEVELS = (0.5, 1.0, 1.5, 2.0, 3.0)
H_OPS = (1.0, 1.5, 2.0)
CONTROLLERS = {"mpc": ["controller=mpc"], "pid_simc": ["controller=pid", "controller.tuning=simc"]}
OUT = Path(__file__).resolve().parent / "results" / "tank_linearisation.json"


def run(controller: list[str], h_op: float, level: float) -> dict:
    over = ["plant=tank", "channel=ideal", "plant.c_std=0", f"plant.h_op={h_op}", *controller]
    over += ["episode.ref_times=[0.0]", f"episode.ref_values=[{level}]"]
    env = make_env(load(over), 1)
    zero = torch.zeros(env.action_spec.shape)  # the fixed controller: no nudge of its parameters
    with torch.no_grad():
        td = env.rollout(300, policy=lambda td: td.set("action", zero), break_when_any_done=False)
    e = (td["next", "ref", "r"] - td["next", "plant", "y"])[0]
    return {"offset": float(e[-50:].mean()), "mse": float((e * e).mean())}


def main() -> None:
    torch.set_num_threads(1)
    rows = []
    for name, over in CONTROLLERS.items():
        for h_op in H_OPS:
            for level in LEVELS:
                r = run(over, h_op, level)
                rows.append({"controller": name, "h_op": h_op, "level": level, **r})
                print(f"{name:9s} h_op={h_op:.1f} r={level:.1f}  offset {r['offset']:+.4f}  "
                      f"mse {r['mse']:.4f}", flush=True)  # fmt: skip
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps({"rows": rows}, indent=1) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
