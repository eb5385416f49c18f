"""The reward options: potential-based shaping, the explicit tracking cost, the Δu² penalty."""

from __future__ import annotations

import pytest
import torch

from cps_bench.config.registry import REWARDS
from cps_bench.config.schema import load
from cps_bench.controllers.assembly import make_env
from cps_bench.envs.rewards import effort_cost, terminal_reward

E = torch.tensor([0.5, -0.2])
E_PREV = torch.tensor([0.3, 0.4])
INTEG = torch.tensor([1.0, -2.0])
INTEG_PREV = torch.tensor([0.5, -1.0])


def test_lya_with_shaping_gamma_is_potential_based():
    cfg = REWARDS["lya"].schema(kappa=10.0, lambda_i=0.1, shaping_gamma=0.9)
    r = REWARDS["lya"].impl(E, E_PREV, INTEG, INTEG_PREV, cfg)
    v_prev = torch.tensor([0.09 + 0.1 * 0.25, 0.16 + 0.1 * 1.0])
    v = torch.tensor([0.25 + 0.1 * 1.0, 0.04 + 0.1 * 4.0])
    torch.testing.assert_close(r, 10 * (v_prev - 0.9 * v))


def test_pro_with_shaping_gamma():
    cfg = REWARDS["pro"].schema(kappa=10.0, shaping_gamma=0.5)
    r = REWARDS["pro"].impl(E, E_PREV, INTEG, INTEG_PREV, cfg)
    torch.testing.assert_close(r, torch.tensor([10 * (0.09 - 0.125), 10 * (0.16 - 0.02)]))


def test_shaping_telescopes_to_the_discounted_potential_difference():
    """sum_k g^k kappa (V_k - g V_{k+1}) = kappa (V_0 - g^N V_N): no per-step cost is left."""
    g, kappa = 0.99, 10.0
    cfg = REWARDS["pro"].schema(kappa=kappa, shaping_gamma=g)
    e = torch.linspace(1.0, 0.0, 31) ** 2
    total = sum(
        g**k * REWARDS["pro"].impl(e[k + 1 : k + 2], e[k : k + 1], e[:1], e[:1], cfg)
        for k in range(30)
    )
    want = kappa * (e[0] ** 2 - g**30 * e[30] ** 2)
    torch.testing.assert_close(total, want.reshape(1))


def test_effort_cost_abs_and_square():
    du, u = torch.tensor([0.5, -2.0]), torch.tensor([1.0, 3.0])
    cfg = REWARDS["lya"].schema(beta_du=0.1, gamma_u=1e-3, du_penalty="abs")
    torch.testing.assert_close(effort_cost(du, u, cfg), torch.tensor([0.05 + 1e-3, 0.2 + 9e-3]))
    cfg = REWARDS["lya"].schema(beta_du=0.1, gamma_u=1e-3, du_penalty="square")
    torch.testing.assert_close(effort_cost(du, u, cfg), torch.tensor([0.025 + 1e-3, 0.4 + 9e-3]))


@pytest.mark.parametrize("mode", ["exp", "lya"])
def test_reward_transform_with_cost_step_by_step(mode):
    over = ["reward.cost=3.0", "reward.shaping_gamma=0.95", "reward.du_penalty=square"]
    cfg = load(["channel=ideal", f"reward={mode}", "episode.steps=30", "controller=pid", *over])
    env = make_env(cfg, 2)
    td = env.reset()
    rc = cfg.reward
    integ = (td["ref", "r"] - td["y_meas"]) * 0.1
    u_prev = torch.zeros(2)
    for k in range(30):
        td.set("action", torch.full((2, 3), 0.2))
        nxt = env.step(td)["next"]
        e_prev = td["ref", "r"] - td["y_meas"]
        e = nxt["ref", "r"] - nxt["y_meas"]
        integ_new = (integ + e * 0.1).clamp(-10, 10)
        u = nxt["controller", "u"]
        want = REWARDS[mode].impl(e, e_prev, integ_new, integ, rc)
        want = want - 0.1 * (u - u_prev).square() - 1e-3 * u.square() - 3.0 * e.square()
        if k == 29:
            want = want + terminal_reward(e, rc)
        torch.testing.assert_close(nxt["reward"].squeeze(-1), want)
        integ, u_prev, td = integ_new, u, nxt
