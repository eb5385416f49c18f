"""run_scenario steps the environment by hand; it records, bit for bit, what TorchRL's
``env.rollout(N, policy, break_when_any_done=False)`` gives for the same episodes: the state
each step starts from and what the step applied (``u``, the parameters in force)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cps_bench.config.scenarios import scenario_config
from cps_bench.config.schema import load
from cps_bench.controllers.assembly import make_env
from cps_bench.controllers.base import controller_of
from cps_bench.evaluation.evaluate import TRAJ_FIELDS, run_scenario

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


@torch.no_grad()
def by_rollout(cfg, scenario: str, policy) -> dict[str, np.ndarray]:
    """The same episodes as one ``env.rollout`` from an explicit reset, fields read from it."""
    cfg_sc = scenario_config(cfg, scenario)
    env = make_env(cfg_sc, cfg.eval.episodes, attacks=[cfg_sc.attack.name], seed=SEED)
    controller_of(env).freeze_norm(True)
    det = cfg.detector.name != "none"
    roll = env.rollout(
        cfg.episode.steps, policy, tensordict=env.reset(), auto_reset=False,
        break_when_any_done=False,
    )  # fmt: skip
    out = {
        "r": roll["ref", "r"],
        "y": roll["plant", "y"],
        "y_meas": roll["detector", "y_raw"] if det else roll["y_meas"],
        "tau": roll["plant", "tau"],
        "attack": roll["attack", "active"],
        "u": roll["next", "plant", "u"],
        "params": roll["next", "controller", "params"],
    }
    if det:
        out.update(alarm=roll["detector", "alarm"], det_stat=roll["detector", "stat"])
    return {k: v.double().numpy() for k, v in out.items()}


@pytest.mark.parametrize(
    ("overrides", "scenario"),
    [(["controller=mpc"], "dos"), (["controller=pid", *DETECTOR], "fdi")],
)
def test_the_step_loop_records_what_env_rollout_records(overrides, scenario):
    cfg = load([*overrides, "eval.episodes=3"])
    n_act = make_env(cfg, 1).action_spec.shape[-1]
    want = by_rollout(cfg, scenario, wiggle(n_act))
    got = run_scenario(cfg, scenario, policy=wiggle(n_act), norm_state=None, seed=SEED).arrays
    assert got["y"].shape == (3, cfg.episode.steps) and set(TRAJ_FIELDS) <= set(got)
    for k in want:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    assert np.ptp(got["params"]) > 0  # the policy did move the parameters
