"""Closed-loop tests of the adaptive (self-tuning PI) and Koopman (EDMDc + MPC) baselines."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from cps_bench.config.schema import load
from cps_bench.controllers.adaptive import pole_placement_pi
from cps_bench.controllers.adaptive_wrapper import AdaptiveWrapper
from cps_bench.controllers.assembly import make_env, open_loop_env
from cps_bench.controllers.koopman_wrapper import KoopmanWrapper, collect_id_data, identify
from tests.controllers.koopman_ref import predict_one, spectral_radius
from tests.tasks import PAPER_TASK

B = 4
STEPS = 300
LAST = 50  # the last 5 s (Ts = 0.1 s)

# Max |r - y| (true y) over the last 5 s, after the reference step 1 -> 2 at t = 5 s.
# Measured over seeds 0..5 with 8 episodes each (see the report of the PR for the numbers):
# * ideal channel, adaptive: ~5e-7 (float32 resolution): with exact measurements the RLS
#   identifies (a, b) exactly after a few samples and the PI has integral action.
# * ideal channel, koopman: 7e-5 .. 6e-4: the MPC has no integral action, so what is left is
#   the steady-state gain error of the identified lifted model.
# * lossy channel: 0.04 .. 0.07 for both: the channel's sensor drift reaches
#   2e-4 * (300 - 90) = 0.042 at the end of the episode, invisible to the controllers (they
#   track the biased measurement), plus measurement noise (sigma 0.01) fed through the loop.
# * ideal channel, fixed PID (manual gains 1.0/0.5/0.05, and SIMC): ~1.5e-4 and ~9e-5, the
#   integral's slow tail; fixed MPC: ~4e-7 (the nominal model has the true static gain K).
BANDS = {
    ("pid", "ideal"): 1e-3,
    ("pid-simc", "ideal"): 1e-3,
    ("mpc", "ideal"): 1e-5,
    ("adaptive", "ideal"): 1e-4,
    ("koopman", "ideal"): 3e-3,
    ("adaptive", "lossy"): 0.1,
    ("koopman", "lossy"): 0.1,
}


def _wrapper(env):
    return next(t for t in env.transform if isinstance(t, AdaptiveWrapper | KoopmanWrapper))


def _rollout(env, steps: int = STEPS):
    zero = torch.zeros(env.action_spec.shape, dtype=env.action_spec.dtype)

    def policy(td):
        return td.set("action", zero.clone())

    return env.rollout(steps, policy, break_when_any_done=False)


@pytest.mark.parametrize("controller,channel", list(BANDS))
def test_settles_on_reference_step(controller: str, channel: str) -> None:
    extra = ["controller.tuning=simc"] if controller == "pid-simc" else []
    name = controller.split("-")[0]
    cfg = load([f"channel={channel}", "attack=none", f"controller={name}", *extra, *PAPER_TASK])
    env = make_env(cfg, B)
    td = _rollout(env)
    r, y = td["next", "ref", "r"], td["next", "plant", "y"]
    assert torch.all(r[:, -LAST:] == 2.0) and torch.all(r[:, :40] == 1.0)
    err = (r - y)[:, -LAST:].abs().max().item()
    assert err < BANDS[controller, channel], err
    u = td["next", "controller", "u"]
    assert torch.isfinite(u).all() and u.min() >= 0.0 and u.max() <= 10.0
    # no start-up kick to the input bound (the adaptive dead zone, the Koopman QP)
    assert u.max() < 6.0, u.max()
    if controller == "koopman":
        assert _wrapper(env).fallbacks == 0


@pytest.mark.parametrize("controller", ["adaptive", "koopman"])
def test_check_env_specs(controller: str) -> None:
    env = make_env(load([f"controller={controller}"]), 3, attacks=["none", "dos", "noise"])
    check_env_specs(env)
    assert env.action_spec.shape == (3, 1)  # dummy action
    td = env.reset()
    n_params = 3 if controller == "adaptive" else 2  # (kp, ki, kd) | (w_y, w_du)
    assert td["observation"].shape == (3, 4 + n_params)  # no clock by default


def test_rls_identifies_true_plant_noise_free() -> None:
    """tau_std=0: tau = 2 in every episode, so a = 1 - Ts/tau = 0.95 and b = Ts K/tau = 0.075."""
    cfg = load(
        ["channel=ideal", "attack=none", "controller=adaptive", "plant.tau_std=0", *PAPER_TASK]
    )
    env = make_env(cfg, 2)
    w = _wrapper(env)
    td = _rollout(env)
    tau = td["plant", "tau"]
    assert torch.all(tau == 2.0)
    a, b = 1.0 - 0.1 / 2.0, 0.1 * 1.5 / 2.0
    # Measured error: 1.1e-4 in a, 7e-5 in b (the same with a float64 env). RLS with a finite
    # P0 = p0 I is least squares regularised towards theta0 (weight 1/p0), and closed-loop
    # regressors [y, u] are nearly collinear, so a trace of the prior remains.
    theta = w.theta
    expected = torch.tensor([[a, b]] * 2, dtype=torch.float64)
    torch.testing.assert_close(theta, expected, rtol=0, atol=5e-4)
    # the first step has no previous sample: gains of theta0; the last ones: of the true plant
    params = td["next", "controller", "params"]
    torch.testing.assert_close(params[:, 0], w.gains_init.expand(2, 3))
    kp, ki = pole_placement_pi(
        torch.tensor(a), torch.tensor(b), 0.1, cl_time_constant=1.0, damping=1.0
    )
    torch.testing.assert_close(params[:, -1], torch.tensor([[kp, ki, 0.0]] * 2), rtol=0, atol=1e-2)


def test_adaptive_resets_per_episode() -> None:
    cfg = load(["channel=ideal", "attack=none", "controller=adaptive", "episode.steps=20"])
    env = make_env(cfg, 2)
    w = _wrapper(env)
    _rollout(env, 20)
    assert not torch.allclose(w.theta, torch.tensor([0.9, 0.1], dtype=torch.float64))
    env.reset()
    torch.testing.assert_close(w.theta, torch.tensor([[0.9, 0.1]] * 2, dtype=torch.float64))
    torch.testing.assert_close(w.params, w.gains_init.expand(2, 3))


@pytest.mark.parametrize("channel", ["ideal", "lossy"])
def test_koopman_one_step_prediction_held_out(channel: str) -> None:
    cfg = load([f"channel={channel}", "controller=koopman", *PAPER_TASK])  # no load in the data
    model = identify(cfg, open_loop_env(cfg))
    Y, U, Y_next = collect_id_data(
        cfg, episodes=4, steps=1200, seed=cfg.seed + 12345, open_loop_env=open_loop_env(cfg)
    )
    assert Y.shape == U.shape == Y_next.shape == (1200,)
    assert U.min() >= 0.0 and U.max() <= 4.0 / 1.5  # default excitation range: y within [0, 4]
    rmse = np.sqrt(np.mean((predict_one(model, Y, U) - Y_next) ** 2))
    naive = np.sqrt(np.mean((Y - Y_next) ** 2))  # "nothing changes"
    nominal = np.sqrt(np.mean((0.95 * Y + 0.075 * U - Y_next) ** 2))  # nominal linear model
    # measured: ideal rmse 0.007..0.009 (0.12..0.20 x naive; what is left is tau varying per
    # episode); lossy 0.040..0.057 (0.73..0.75 x naive, 0.98..1.0 x nominal: held and late
    # packets set a floor that no model of y_meas alone can beat)
    if channel == "ideal":
        assert rmse < 0.015 and rmse < 0.3 * naive, (rmse, naive)
    else:
        assert rmse < 0.85 * naive and rmse < 1.05 * nominal, (rmse, naive, nominal)


def test_koopman_same_seed_same_model() -> None:
    m1 = _identify(["controller=koopman"])
    m2 = _wrapper(make_env(load(["controller=koopman"]), 2)).model
    m3 = _identify(["controller=koopman", "seed=1"])
    np.testing.assert_array_equal(m1.A, m2.A)
    np.testing.assert_array_equal(m1.B, m2.B)
    assert not np.array_equal(m1.A, m3.A)
    assert m1.A.shape == (6, 6) and spectral_radius(m1) < 1.01


def _identify(overrides):
    cfg = load(overrides)
    return identify(cfg, open_loop_env(cfg))
