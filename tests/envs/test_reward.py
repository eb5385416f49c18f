from __future__ import annotations

import math

import pytest
import torch

from cps_bench.config.registry import REWARDS
from cps_bench.config.schema import load
from cps_bench.controllers.assembly import make_env
from cps_bench.envs.rewards import terminal_reward

E = torch.tensor([0.5, -0.2])
E_PREV = torch.tensor([0.3, 0.4])
INTEG = torch.tensor([1.0, -2.0])
INTEG_PREV = torch.tensor([0.5, -1.0])


def test_exp():
    r = REWARDS["exp"].impl(E, E_PREV, INTEG, INTEG_PREV, REWARDS["exp"].schema(alpha=2.0))
    torch.testing.assert_close(r, torch.tensor([-(math.e - 1), -(math.exp(0.4) - 1)]))


def test_pro():
    r = REWARDS["pro"].impl(
        E, E_PREV, INTEG, INTEG_PREV, REWARDS["pro"].schema(kappa=10.0, shaping_gamma=1.0)
    )
    torch.testing.assert_close(r, torch.tensor([10 * (0.09 - 0.25), 10 * (0.16 - 0.04)]))


def test_lya():
    r = REWARDS["lya"].impl(
        E,
        E_PREV,
        INTEG,
        INTEG_PREV,
        REWARDS["lya"].schema(kappa=10.0, lambda_i=0.1, shaping_gamma=1.0),
    )
    v_prev = torch.tensor([0.09 + 0.1 * 0.25, 0.16 + 0.1 * 1.0])
    v = torch.tensor([0.25 + 0.1 * 1.0, 0.04 + 0.1 * 4.0])
    torch.testing.assert_close(r, 10 * (v_prev - v))


def test_lin():
    r = REWARDS["lin"].impl(E, E_PREV, INTEG, INTEG_PREV, REWARDS["lin"].schema(alpha_err=1.5))
    torch.testing.assert_close(r, torch.tensor([-0.75, -0.3]))


def test_terminal_reward_interpolates():
    cfg = REWARDS["lya"].schema(r_win=10.0, r_fail=-10.0, e_max=0.5)
    r = terminal_reward(torch.tensor([0.0, 0.25, -0.5, 2.0]), cfg)
    torch.testing.assert_close(r, torch.tensor([10.0, 0.0, -10.0, -10.0]))


@pytest.mark.parametrize("mode", ["exp", "pro", "lya", "lin"])
def test_reward_transform_step_by_step(mode):
    """The env's reward equals the formula on the logged signals, terminal step included."""
    literal = ["reward.shaping_gamma=1.0", "reward.cost=0.0", "reward.du_penalty=abs"]
    cfg = load(["channel=ideal", f"reward={mode}", "episode.steps=20", "controller=pid", *literal])
    env = make_env(cfg, 3)
    td = env.reset()
    rc = cfg.reward
    integ = (td["ref", "r"] - td["y_meas"]) * 0.1
    u_prev = torch.zeros(3)
    for k in range(20):
        td.set("action", torch.full((3, 3), 0.01))
        out = env.step(td)
        nxt = out["next"]
        e_prev = td["ref", "r"] - td["y_meas"]
        e = nxt["ref", "r"] - nxt["y_meas"]
        integ_new = (integ + e * 0.1).clamp(-10, 10)
        u = nxt["controller", "u"]
        expected = REWARDS[mode].impl(e, e_prev, integ_new, integ, rc)
        expected = expected - 0.1 * (u - u_prev).abs() - 1e-3 * u.square()
        if k == 19:
            expected = expected + terminal_reward(e, rc)
            assert bool(nxt["truncated"].all())
        torch.testing.assert_close(nxt["reward"].squeeze(-1), expected)
        integ, u_prev, td = integ_new, u, nxt
