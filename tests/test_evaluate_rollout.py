"""run_scenario records through ``env.rollout``: its trajectories are, bit for bit, those of
stepping the environment by hand (policy, step, record the step's input and what it applied)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cps_bench.assembly import make_env
from cps_bench.config import load
from cps_bench.controllers.base import controller_of
from cps_bench.evaluate import TRAJ_FIELDS, run_scenario
from cps_bench.scenarios import scenario_config

SEED = 7
DETECTOR = [
    "detector=cusum",
    "detector.response=model",
    "detector.threshold=6",
    "detector.sigma=0.05",
]


def wiggle(n_act: int):
    """A policy whose action depends on the observation (so the recorded order matters)."""

    def policy(td):
        obs = td.get("observation")
        td.set("action", 0.3 * torch.sin(7 * obs.sum(-1, keepdim=True)).expand(-1, n_act))
        return td

    return policy


def by_hand(cfg, scenario: str, policy) -> dict[str, np.ndarray]:
    """The evaluation loop written out: reset, then N times policy -> step -> record."""
    cfg_sc = scenario_config(cfg, scenario)
    env = make_env(cfg_sc, cfg.eval.episodes, attacks=[cfg_sc.attack.name], seed=SEED)
    controller_of(env).freeze_norm(True)
    det = cfg.detector.name != "none"
    keys = {
        "r": ("ref", "r"),
        "y": ("plant", "y"),
        "y_meas": ("detector", "y_raw") if det else "y_meas",
        "tau": ("plant", "tau"),
        "attack": ("attack", "active"),
    }
    if det:
        keys.update(alarm=("detector", "alarm"), det_stat=("detector", "stat"))
    cols = {k: [] for k in (*keys, "u", "params")}
    td = env.reset()
    for _ in range(cfg.episode.steps):
        td = env.step(policy(td))
        nxt = td.get("next")
        for name, key in keys.items():
            cols[name].append(td.get(key))
        cols["u"].append(nxt.get(("plant", "u")))
        cols["params"].append(nxt.get(("controller", "params")))
        td = nxt
    return {k: torch.stack(v, 1).double().numpy() for k, v in cols.items()}


@pytest.mark.parametrize(
    ("overrides", "scenario"),
    [(["controller=mpc"], "dos"), (["controller=pid", *DETECTOR], "fdi")],
)
def test_rollout_records_what_stepping_by_hand_records(overrides, scenario):
    cfg = load([*overrides, "eval.episodes=3"])
    n_act = make_env(cfg, 1).action_spec.shape[-1]
    want = by_hand(cfg, scenario, wiggle(n_act))
    got = run_scenario(cfg, scenario, policy=wiggle(n_act), norm_state=None, seed=SEED).arrays
    assert got["y"].shape == (3, cfg.episode.steps)
    for k in want:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    assert set(TRAJ_FIELDS) <= set(got)
    assert np.ptp(got["params"]) > 0  # the policy did move the parameters
