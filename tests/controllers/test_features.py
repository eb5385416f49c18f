"""controller.obs=extended: innovation, its running means, the hold counter, integral, log parameters."""

from __future__ import annotations

import pytest
import torch

from cps_bench.config.schema import load
from cps_bench.controllers.assembly import make_env
from cps_bench.controllers.base import controller_of
from cps_bench.controllers.features import InnovationFeatures
from tests.tasks import PAPER_TASK

NOMINAL = ["channel=ideal", "plant.tau_std=0.0", "controller.obs=extended", *PAPER_TASK]


@pytest.mark.parametrize("controller", ["pid", "mpc"])
def test_innovation_is_zero_on_the_nominal_plant_without_noise(controller):
    env = make_env(load([f"controller={controller}", *NOMINAL]), 2, seed=3)
    ctrl = controller_of(env)
    td = env.reset()
    nus = []
    for k in range(60):
        td.set("action", torch.full((2, ctrl.action_dim), 0.3 if k % 7 == 0 else -0.1))
        td = env.step(td)["next"]
        nus.append(ctrl.features.last[0].clone())
    nus = torch.stack(nus)
    assert nus.abs().max() < 1e-5
    # off the nominal plant (tau drawn per episode) the innovation is not zero
    env = make_env(load([f"controller={controller}", "channel=ideal", "plant.tau_std=0.5"]), 2)
    ctrl = controller_of(env)
    td = env.reset()
    for _ in range(30):
        td.set("action", torch.zeros(2, ctrl.action_dim))
        td = env.step(td)["next"]
    assert ctrl.features.last[1].max() > 1e-4  # 10x the nominal bound above
    n_p = ctrl.n_params
    assert td["observation"].shape == (2, 9 + n_p)


def test_innovation_by_hand_on_a_scripted_trajectory():
    f = InnovationFeatures(0.9, 0.2, num_envs=1, ema=0.5, dtype=torch.float64)
    f.reset(torch.tensor([True]), torch.tensor([1.0], dtype=torch.float64))
    y = [1.5, 1.5, 1.5, 2.0]
    u = [1.0, 0.0, 2.0, 1.0]
    # nu_k = y_k - (0.9 y_{k-1} + 0.2 u_{k-1})
    want_nu = [1.5 - 1.1, 1.5 - 1.35, 1.5 - 1.75, 2.0 - 1.55]
    m_abs = m_sq = 0.0
    for k, (yk, uk) in enumerate(zip(y, u)):
        out = f.step(
            torch.tensor([yk], dtype=torch.float64), torch.tensor([uk], dtype=torch.float64)
        )
        nu = want_nu[k]
        m_abs = 0.5 * m_abs + 0.5 * abs(nu)
        m_sq = 0.5 * m_sq + 0.5 * nu * nu
        held = [0, 1, 2, 0][k]
        torch.testing.assert_close(
            out[:, 0], torch.tensor([nu, m_abs, m_sq, held], dtype=torch.float64)
        )


def test_dos_counter_counts_held_steps_in_the_window():
    no_drops = ["channel.p_drop=0.0", "channel.max_delay=0", "channel.drift_rate=0.0"]
    cfg = load(["controller=mpc", "attack=dos", "controller.obs=extended", *no_drops])
    env = make_env(cfg, 2, seed=0)
    ctrl = controller_of(env)
    td = env.reset()
    held, active = [], []
    for _ in range(cfg.episode.steps - 1):
        td.set("action", torch.zeros(2, ctrl.action_dim))
        td = env.step(td)["next"]
        held.append(ctrl.features.last[3, 0].item())
        active.append(bool(td["attack", "active"][0]))
    k_a = active.index(True)
    k_b = len(active) - active[::-1].index(True)
    # DoS holds the value received at the window's first step: 0, 1, 2, ... until it ends
    assert held[k_a:k_b] == [float(i) for i in range(k_b - k_a)]
    assert max(held[:k_a]) == 0 and held[k_b] == 0


def test_reset_restarts_only_the_masked_episodes():
    env = make_env(load(["controller=pid", *NOMINAL]), 2, seed=1)
    ctrl = controller_of(env)
    td = env.reset()
    for _ in range(5):
        td.set("action", torch.zeros(2, 3))
        td = env.step(td)["next"]
    before = ctrl.features.last.clone()
    td.set("_reset", torch.tensor([[True], [False]]))
    env.reset(td)
    assert torch.equal(ctrl.features.last[:, 0], torch.zeros(4))
    assert torch.equal(ctrl.features.last[:, 1], before[:, 1])


def test_integral_and_log_parameters_in_the_observation():
    env = make_env(load(["controller=pid", *NOMINAL]), 1, seed=2)
    ctrl = controller_of(env)
    td = env.reset()
    torch.testing.assert_close(ctrl.param_features(), torch.zeros(1, 3))
    td.set("action", torch.tensor([[1.0, -1.0, 0.0]]))
    td = env.step(td)["next"]
    # residual: log K = log K_0 + 0.7 a, observed as log((K + eps) / (K_0 + eps))
    eps = 1e-3 * torch.tensor([10.0, 10.0, 2.0])
    k0 = torch.tensor([1.0, 0.5, 0.05])
    k = k0 * torch.exp(torch.tensor([0.7, -0.7, 0.0]))
    torch.testing.assert_close(ctrl.param_features()[0], torch.log((k + eps) / (k0 + eps)))
    obs = td["observation"][0]
    torch.testing.assert_close(obs[9:12], ctrl.param_features()[0])
    # the integral fed to the norm is the PID's integral state
    raw = ctrl.raw_features(td["y_meas"], td["ref", "r"])
    assert raw[8, 0] == ctrl.integ[0]


def test_paper_observation_unchanged():
    env = make_env(load(["controller=mpc", "controller.obs=paper", "channel=ideal"]), 2)
    td = env.rollout(3)
    assert td["observation"].shape == (2, 3, 6)
    assert controller_of(env).features is None
