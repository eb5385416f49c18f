"""Behaviour of the controllers that the mutation run showed untested.

Argument checks (message names the argument), masks given as 0/1 numbers, the fitted
Koopman model's lifting range, ``lift`` on a non-CPU device, the MPC's error integral,
failed solves on the instance-by-instance paths, and the batched QP's float64 bounds.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cps_bench.config.schema import load
from cps_bench.controllers.adaptive import BatchedRLS
from cps_bench.controllers.assembly import make_env
from cps_bench.controllers.base import controller_of
from cps_bench.controllers.koopman import excitation_inputs, fit_edmdc, lift
from cps_bench.controllers.mpc_qp import MPCQP
from tests.controllers.koopman_ref import predict_one

THETA0 = (0.9, 0.1)


# -- BatchedRLS ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"forgetting": 0.0}, r"forgetting must be in \(0, 1\], got 0.0"),
        ({"forgetting": 1.5}, r"forgetting must be in \(0, 1\], got 1.5"),
        ({"p0": 0.0}, r"p0 must be > 0, got 0.0"),
        ({"p0": 0.0, "max_trace": 1.0}, r"p0 must be > 0, got 0.0"),
        ({"p0": -1.0}, r"p0 must be > 0, got -1.0"),
    ],
)
def test_rls_rejects_bad_arguments_naming_them(kwargs: dict, match: str) -> None:
    full = {"forgetting": 0.99, "p0": 100.0, "theta0": THETA0} | kwargs
    with pytest.raises(ValueError, match=match):
        BatchedRLS(2, **full)


def test_rls_accepts_masks_given_as_numbers() -> None:
    """A 0/1 mask (integer tensor, uint8 array) selects rows like a boolean one."""
    rls = BatchedRLS(3, forgetting=1.0, p0=100.0, theta0=THETA0, dtype=torch.float64)
    y_prev, u_prev = torch.tensor([1.0, 2.0, 0.5]), torch.tensor([3.0, 1.0, 2.0])
    y = 0.8 * y_prev + 0.3 * u_prev
    # only row 1 is updated; rows 0 and 2 keep theta0 and P0
    rls.update(y_prev, u_prev, y, mask=np.array([0, 1, 0], dtype=np.uint8))
    theta = rls.theta
    assert theta[0].tolist() == list(THETA0) and theta[2].tolist() == list(THETA0)
    # one RLS step from theta0 with P0 = 100 I: theta += P0 phi e / (1 + phi' P0 phi)
    phi = torch.tensor([2.0, 1.0], dtype=torch.float64)
    e = float(y[1]) - (0.9 * 2.0 + 0.1 * 1.0)
    expected = torch.tensor(THETA0, dtype=torch.float64) + 100.0 * phi * e / (1.0 + 100.0 * 5.0)
    torch.testing.assert_close(theta[1], expected, rtol=1e-12, atol=1e-12)
    assert torch.equal(rls.P[0], 100.0 * torch.eye(2, dtype=torch.float64))
    # reset with an integer mask: row 1 back to theta0 and P0, nothing else touched
    rls.update(y_prev, u_prev, y)
    before = rls.theta
    rls.reset(mask=torch.tensor([0, 1, 0]))
    assert rls.theta[1].tolist() == list(THETA0)
    assert torch.equal(rls.P[1], 100.0 * torch.eye(2, dtype=torch.float64))
    assert torch.equal(rls.theta[[0, 2]], before[[0, 2]])


# -- Koopman model ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n_steps": -1}, r"n_steps must be >= 0, got -1"),
        ({"u_min": 2.0, "u_max": 1.0}, r"need u_min <= u_max, got 2.0, 1.0"),
    ],
)
def test_excitation_inputs_reject_bad_arguments_naming_them(kwargs: dict, match: str) -> None:
    full = {"n_steps": 10, "u_min": 0.0, "u_max": 1.0, "rng": np.random.default_rng(0)} | kwargs
    with pytest.raises(ValueError, match=match):
        excitation_inputs(**full)


def test_fitted_model_lifts_with_the_range_it_was_fitted_on() -> None:
    """Dynamics y+ = 0.5 y + y^2 / 10 + 0.3 u lie in the span of lift(y, 2) on [0, 10].

    With ``y_range=(0, 10)`` the second feature is ``y^2 / 10`` (scale ``s = 10``), so the
    least-squares fit is exact and the model predicts ``y+`` by hand: at ``y = 2, u = 1``,
    ``1 + 0.4 + 0.3 = 1.7``. Predicting with another range (``s = 4``) would give 2.3.
    """
    rng = np.random.default_rng(0)
    y = rng.uniform(0.0, 10.0, 200)
    u = rng.uniform(0.0, 2.0, 200)
    y_next = 0.5 * y + y * y / 10.0 + 0.3 * u
    model = fit_edmdc(y, u, y_next, n_features=2, ridge=0.0, y_range=(0.0, 10.0))
    np.testing.assert_allclose(predict_one(model, 2.0, 1.0), 1.7, rtol=0, atol=1e-9)
    np.testing.assert_allclose(predict_one(model, y, u), y_next, rtol=0, atol=1e-9)
    np.testing.assert_allclose(model.rollout(2.0, np.array([1.0]))[0], 1.7, rtol=0, atol=1e-9)


def test_fit_needs_one_sample_more_than_regressors_even_with_ridge() -> None:
    n = 3  # n features + 1 input = 4 regressors
    rng = np.random.default_rng(1)
    y, u = rng.uniform(0.0, 4.0, n + 1), rng.uniform(0.0, 2.0, n + 1)
    with pytest.raises(ValueError, match=r"need at least 4 finite samples, got 3"):
        fit_edmdc(y[:n], u[:n], y[:n], n_features=n, ridge=1e-3)
    # a non-finite sample does not count
    y_nan = y.copy()
    y_nan[0] = np.nan
    with pytest.raises(ValueError, match=r"need at least 4 finite samples, got 3"):
        fit_edmdc(y_nan, u, y, n_features=n, ridge=1e-3)
    assert fit_edmdc(y, u, y, n_features=n, ridge=1e-3).n_features == n


def test_lift_keeps_the_device_of_a_torch_input() -> None:
    """On the meta device (shapes only) every feature, RBFs included, stays on that device."""
    y = torch.empty(5, 2, dtype=torch.float64, device="meta")
    z = lift(y, 6)
    assert z.device.type == "meta" and z.shape == (5, 2, 6) and z.dtype == torch.float64


# -- MPC -------------------------------------------------------------------------------------
def test_mpc_integral_is_the_running_sum_of_the_measured_error() -> None:
    """I_k = I_{k-1} + (r_k - y_meas_k) Ts (clamped at i_max), summed by hand from the steps."""
    cfg = load(["controller=mpc", "channel=ideal"])
    env = make_env(cfg, 2)
    ctrl = controller_of(env)
    td = env.reset()
    total = torch.zeros(2, dtype=torch.float64)
    for _ in range(15):
        total += (td["ref", "r"].double() - td["y_meas"].double()) * cfg.plant.Ts
        td.set("action", env.action_spec.zero())
        td = env.step(td)["next"]
    assert bool((total > 0.1).all())  # the output starts below the reference
    assert total.max() < cfg.controller.i_max  # the clamp does not bind here
    torch.testing.assert_close(ctrl.integral_state().double(), total, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(("solver", "n_envs"), [("fast", 1), ("clarabel", 2)])
def test_failed_solve_holds_input_on_the_instance_paths(solver: str, n_envs: int) -> None:
    """On the single-instance paths (fast at batch size 1, clarabel) a solve that fails (a NaN
    measurement: no finite QP) holds that episode's u_{k-1}; the other episode is solved."""
    env = make_env(load(["controller=mpc", "channel=ideal", f"controller.solver={solver}"]), n_envs)
    ctrl = controller_of(env)
    td = env.reset()
    for _ in range(5):
        td.set("action", env.action_spec.zero())
        td = env.step(td)["next"]
    u_before = td["controller", "u"].clone()
    assert ctrl.fallbacks == 0
    y = td["y_meas"].clone()
    y[0] = float("nan")
    td.set("y_meas", y)
    td.set("action", env.action_spec.zero())
    nxt = env.step(td)["next"]
    assert nxt["controller", "u"][0] == u_before[0]
    assert ctrl.fallbacks == 1
    if n_envs > 1:  # the finite episode got a fresh solve (the output has moved since)
        assert torch.isfinite(nxt["controller", "u"][1:]).all()
        assert (nxt["controller", "u"][1:] != u_before[1:]).all()


def test_batched_solver_is_exact_for_a_bound_that_is_no_float32_number() -> None:
    """u_max = 4.7 (not a float32 value): the batched active set solves every instance
    itself (no Clarabel) and agrees with the single-instance exact path to 1e-12."""
    qp = MPCQP([[0.95]], [[0.075]], [[1.0]], ny=20, nu=5, u_min=0.0, u_max=4.7)
    rng = np.random.default_rng(0)
    n = 64
    x0, r = rng.uniform(-1.0, 12.0, (n, 1)), rng.uniform(0.0, 4.0, n)
    up = rng.uniform(0.0, 4.7, n)
    wy = np.exp(rng.uniform(np.log(0.1), np.log(100.0), n))
    wd = np.exp(rng.uniform(np.log(0.01), np.log(10.0), n))
    ref = np.array([qp.solve_fast(x0[i], r[i], up[i], wy[i], wd[i])[0] for i in range(n)])
    assert (ref >= 4.7 - 1e-9).any(axis=1).sum() >= 8  # the upper bound binds in many cases
    u0, ok = qp.solve_batch(*(torch.as_tensor(v) for v in (x0, r, up, wy, wd)))
    assert bool(ok.all()) and qp.clarabel_calls == 0
    np.testing.assert_allclose(u0.numpy(), ref[:, 0], rtol=0, atol=1e-12)


def test_integral_state_is_zero_for_a_controller_that_keeps_none() -> None:
    """The Koopman MPC has no error integral: it reports zeros ``[B]``, not an error."""
    env = make_env(load(["controller=koopman", "controller.id_steps=400"]), 3)
    ctrl = controller_of(env)
    env.rollout(3)
    integ = ctrl.integral_state()
    assert integ.shape == (3,) and integ.dtype == ctrl.dtype
    assert torch.equal(integ, torch.zeros(3, dtype=ctrl.dtype))
