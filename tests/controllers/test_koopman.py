"""Tests of the EDMD-with-control Koopman model."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cps_bench.controllers.koopman import (
    KoopmanModel,
    excitation_inputs,
    fit_edmdc,
    lift,
)
from tests.controllers.koopman_ref import predict_one, spectral_radius

TS, K_PLANT = 0.1, 1.5
U_MAX = 4.0 / K_PLANT  # steady state y = K u covers the operating range 0..4
SIGMA = 0.01


def simulate(seed: int, episodes: int, n_steps: int, *, tau=None, sigma: float = SIGMA):
    """First-order plant, tau ~ U[1.5, 2.5] per episode; returns (Y_true, Y_meas, U)."""
    rng = np.random.default_rng(seed)
    tau = rng.uniform(1.5, 2.5, episodes) if tau is None else np.full(episodes, tau)
    a, b = 1.0 - TS / tau, TS * K_PLANT / tau
    U = np.stack(
        [excitation_inputs(n_steps, u_min=0.0, u_max=U_MAX, rng=rng) for _ in range(episodes)]
    )
    Y = np.zeros((episodes, n_steps + 1))
    Y[:, 0] = rng.uniform(0.0, 4.0, episodes)
    for k in range(n_steps):
        Y[:, k + 1] = a * Y[:, k] + b * U[:, k]
    return Y, Y + sigma * rng.standard_normal(Y.shape), U


def test_lift_features() -> None:
    y = np.linspace(0.0, 4.0, 41)
    for n in (1, 2, 3, 6, 10):
        Z = lift(y, n)
        assert Z.shape == (41, n) and Z.dtype == np.float64
        np.testing.assert_array_equal(Z[:, 0], y)  # C = e_1
        assert np.abs(Z).max() <= 4.0 + 1e-12  # every feature O(1..4) on the range
    Z = lift(y, 6)
    assert np.abs(Z[:, 2:]).max() <= 1.0 and Z[:, 2:].max(0).min() > 0.99  # RBFs peak on grid
    # normalised regression matrix is well conditioned (ridge hardly needed)
    Zs = Z / np.sqrt((Z**2).mean(0))
    assert np.linalg.cond(Zs.T @ Zs / len(y)) < 1e6
    # batch shapes and torch in -> torch out, same values, dtype kept
    yb = np.random.default_rng(0).uniform(0, 4, (3, 5))
    Zt = lift(torch.as_tensor(yb, dtype=torch.float32), 6)
    assert isinstance(Zt, torch.Tensor) and Zt.shape == (3, 5, 6) and Zt.dtype == torch.float32
    np.testing.assert_allclose(Zt.numpy(), lift(yb, 6), rtol=1e-5, atol=1e-6)
    assert lift(2.0, 3).shape == (3,)
    with pytest.raises(ValueError):
        lift(y, 0)


def test_excitation_inputs() -> None:
    u = excitation_inputs(2000, u_min=0.0, u_max=10.0, rng=np.random.default_rng(1))
    assert u.shape == (2000,) and u.min() >= 0.0 and u.max() <= 10.0
    assert u.min() < 1.0 and u.max() > 9.0  # levels spread over the range
    change = np.flatnonzero(np.diff(u) != 0) + 1
    holds = np.diff(np.concatenate([[0], change]))
    assert holds.min() >= 5 and holds.max() <= 30 and len(holds) > 2000 / 30
    assert 12 < holds.mean() < 23  # mean of U{5..30} = 17.5
    u2 = excitation_inputs(2000, u_min=0.0, u_max=10.0, rng=np.random.default_rng(1))
    np.testing.assert_array_equal(u, u2)
    u3 = excitation_inputs(2000, u_min=0.0, u_max=10.0, rng=np.random.default_rng(2))
    assert not np.array_equal(u, u3)
    u4 = excitation_inputs(
        50, u_min=2.0, u_max=3.0, rng=np.random.default_rng(0), hold_min=1, hold_max=1
    )
    assert ((u4 >= 2.0) & (u4 <= 3.0)).all() and np.all(np.diff(u4) != 0)


@pytest.mark.parametrize("n_features", [3, 6, 10])
def test_edmdc_predicts_held_out_data(n_features: int) -> None:
    _, Ym, U = simulate(seed=0, episodes=8, n_steps=500)
    model = fit_edmdc(Ym[:, :-1], U, Ym[:, 1:], n_features=n_features, ridge=1e-6)
    assert model.A.shape == (n_features, n_features)
    assert model.B.shape == (n_features, 1)
    np.testing.assert_array_equal(model.C, np.eye(1, n_features))
    # stable model from stable data (the RBFs nearly span the constant: an eigenvalue ~ 1)
    assert spectral_radius(model) <= 1.0 + 1e-3

    Yt, Ym, U = simulate(seed=123, episodes=4, n_steps=500)  # held-out seed, other taus
    pred = predict_one(model, Ym[:, :-1], U)
    rmse1 = np.sqrt(np.mean((pred - Ym[:, 1:]) ** 2))
    # Threshold 0.03: the floor vs noisy targets is sqrt(1 + a^2) sigma ~ 0.014 (noise on
    # y_k and y_{k+1}), plus the unobservable per-episode tau (one y-only model for
    # tau in [1.5, 2.5]: |d(Ts/tau)| <= 0.015 times |K u - y| <= 4) adds ~0.01 RMS.
    # Persistence (y_next = y) scores ~0.05 here, so the threshold is not trivially met.
    assert rmse1 < 0.03, rmse1
    persistence = np.sqrt(np.mean((Ym[:, :-1] - Ym[:, 1:]) ** 2))
    assert persistence > 0.03, persistence

    # 50-step free run of the lifted linear model (what an MPC on it predicts) from windows
    sq = [
        (model.rollout(Ym[:, s], U[:, s : s + 50]) - Yt[:, s + 1 : s + 51]) ** 2
        for s in range(0, 450, 50)
    ]
    rmse50 = np.sqrt(np.mean(sq))
    assert rmse50 < 0.2, rmse50


def test_edmdc_one_feature_recovers_linear_plant() -> None:
    tau = 1.7
    a, b = 1.0 - TS / tau, TS * K_PLANT / tau
    Y, _, U = simulate(seed=5, episodes=3, n_steps=300, tau=tau, sigma=0.0)
    model = fit_edmdc(Y[:, :-1], U, Y[:, 1:], n_features=1, ridge=1e-10)
    assert abs(model.A[0, 0] - a) < 1e-3 and abs(model.B[0, 0] - b) < 1e-3, (model.A, model.B)
    assert abs(model.A[0, 0] - a) < 1e-6  # in fact exact up to the tiny ridge
    # the model reproduces the plant: one step and free run
    np.testing.assert_allclose(predict_one(model, Y[:, :-1], U), Y[:, 1:], atol=1e-5)
    np.testing.assert_allclose(model.rollout(Y[:, 0], U), Y[:, 1:], atol=1e-4)


def test_rollout_is_the_lifted_model_and_nan_samples_drop() -> None:
    _, Ym, U = simulate(seed=7, episodes=4, n_steps=300)
    Yn, Un = Ym[:, :-1].copy(), U.copy()
    Yn[0, 10] = np.nan  # dropped, not propagated
    model = fit_edmdc(Yn, Un, Ym[:, 1:], n_features=6, ridge=1e-6)
    assert np.isfinite(model.A).all() and np.isfinite(model.B).all()
    y0, u = np.array([0.5, 2.0, 3.5]), np.array([0.3, 1.0, 2.5])
    z = lift(y0, 6)
    manual = (z @ model.A.T + u[:, None] * model.B.T) @ model.C.T
    roll = model.rollout(y0, np.stack([u, u], -1))
    assert roll.shape == (3, 2)
    np.testing.assert_allclose(roll[:, 0], manual[:, 0], rtol=1e-12)
    assert isinstance(model, KoopmanModel) and model.n_features == 6
