"""Tests of the indirect self-tuning regulator math (RLS + pole-placement PI)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cps_bench.controllers.adaptive import (
    BatchedRLS,
    desired_characteristic,
    pole_placement_pi,
)

TS, K_PLANT = 0.1, 1.5


def plant(tau: float | torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    tau = torch.as_tensor(tau, dtype=torch.float64)
    return 1.0 - TS / tau, TS * K_PLANT / tau


def excitation(n_steps: int, batch: int, seed: int) -> torch.Tensor:
    """[T, B] inputs in [0, 10]: PRBS, multi-level, sum of sines, slow ramp + dither."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(n_steps, dtype=torch.float64)
    prbs = 10.0 * (torch.rand(n_steps // 5 + 1, generator=g) > 0.5).double().repeat_interleave(5)
    levels = (10.0 * torch.rand(n_steps // 12 + 1, generator=g)).double().repeat_interleave(12)
    sines = 5.0 + 3.0 * torch.sin(0.07 * t) + 2.0 * torch.sin(0.31 * t)
    ramp = 10.0 * t / n_steps + 0.5 * torch.randn(n_steps, generator=g).double()
    cols = [prbs[:n_steps], levels[:n_steps], sines, ramp]
    return torch.stack([cols[i % 4] for i in range(batch)], dim=1).clamp(0.0, 10.0)


def run_rls(rls: BatchedRLS, a: torch.Tensor, b: torch.Tensor, u: torch.Tensor, step_fn=None):
    """Simulate y_{k+1} = a y_k + b u_k (float64) and feed RLS; a, b may vary via step_fn."""
    y = torch.zeros(u.shape[1], dtype=torch.float64)
    for k in range(u.shape[0]):
        if step_fn is not None:
            a, b = step_fn(k)
        y_next = a * y + b * u[k]
        rls.update(y.to(rls.dtype), u[k].to(rls.dtype), y_next.to(rls.dtype))
        y = y_next
    return rls.theta.double()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_rls_identifies_plant(dtype: torch.dtype) -> None:
    a, b = plant(1.7)
    rls = BatchedRLS(4, forgetting=1.0, p0=100.0, theta0=(0.9, 0.1), dtype=dtype)
    assert rls.theta.dtype == dtype
    theta = run_rls(rls, a, b, excitation(300, 4, seed=0))
    err = (theta - torch.stack([a, b])).abs()
    assert err.max().item() < 1e-3, theta
    # also with the default forgetting used by the controller
    rls = BatchedRLS(4, forgetting=0.99, p0=100.0, theta0=(0.9, 0.1), dtype=dtype)
    theta = run_rls(rls, a, b, excitation(300, 4, seed=1))
    assert (theta - torch.stack([a, b])).abs().max().item() < 1e-3, theta
    # P stays symmetric and positive definite
    P = rls.P.double()
    assert torch.allclose(P, P.mT)
    assert (torch.linalg.eigvalsh(P) > 0).all()


def test_rls_tracks_parameter_change_with_forgetting() -> None:
    a1, b1 = plant(1.7)
    a2, b2 = plant(2.3)

    def params(k: int):
        return (a1, b1) if k < 150 else (a2, b2)

    u = excitation(300, 4, seed=2)
    true2 = torch.stack([a2, b2])
    rls = BatchedRLS(4, forgetting=0.95, p0=100.0, theta0=(0.9, 0.1))
    theta = run_rls(rls, a1, b1, u, params)
    assert (theta - true2).abs().max().item() < 1e-3, theta
    # without forgetting the old data bias the estimate: the test above is not trivial
    rls = BatchedRLS(4, forgetting=1.0, p0=100.0, theta0=(0.9, 0.1))
    theta = run_rls(rls, a1, b1, u, params)
    assert (theta - true2).abs().max().item() > 3e-3, theta


def test_rls_covariance_windup_is_bounded() -> None:
    """Constant regressor (settled loop) with forgetting: trace(P) stays <= 2 p0."""
    rls = BatchedRLS(2, forgetting=0.9, p0=10.0, theta0=(0.5, 0.5))
    y = torch.full((2,), 1.5)
    u = torch.full((2,), 1.0)
    for _ in range(500):
        rls.update(y, u, y)  # consistent with a + b/1.5 = 1, but only one direction excited
    tr = rls.P.diagonal(dim1=-2, dim2=-1).sum(-1)
    assert (tr <= 20.0 * (1 + 1e-5)).all() and (tr > 1.0).all(), tr
    assert torch.isfinite(rls.theta).all()
    a, b = rls.theta.unbind(-1)
    assert torch.allclose(a * 1.5 + b, torch.full((2,), 1.5), atol=1e-4)
    # non-finite measurements are skipped, not propagated
    before = rls.theta
    rls.update(y, u, torch.tensor([float("nan"), 1.5]))
    assert torch.isfinite(rls.theta).all()
    assert torch.equal(rls.theta[0], before[0])


def test_rls_partial_reset_and_mask() -> None:
    a, b = plant(2.0)
    rls = BatchedRLS(4, forgetting=0.99, p0=50.0, theta0=(0.8, 0.2))
    run_rls(rls, a, b, excitation(60, 4, seed=3))
    theta_before, P_before = rls.theta, rls.P
    assert not torch.allclose(theta_before, torch.tensor([0.8, 0.2]).expand(4, 2))
    mask = torch.tensor([True, False, True, False])
    rls.reset(mask)
    theta, P = rls.theta, rls.P
    for i in (0, 2):
        assert torch.equal(theta[i], torch.tensor([0.8, 0.2]))
        assert torch.equal(P[i], 50.0 * torch.eye(2))
    for i in (1, 3):
        assert torch.equal(theta[i], theta_before[i])
        assert torch.equal(P[i], P_before[i])
    # masked update leaves False rows untouched
    upd = torch.tensor([False, True, False, False])
    rls.update(torch.ones(4), torch.ones(4), torch.full((4,), 3.0), mask=upd)
    assert torch.equal(rls.theta[[0, 2, 3]], theta[[0, 2, 3]])
    assert not torch.equal(rls.theta[1], theta[1])
    rls.reset()
    assert torch.equal(rls.theta, torch.tensor([0.8, 0.2]).expand(4, 2))


def test_control_model_clamps_without_touching_estimate() -> None:
    rls = BatchedRLS(3, forgetting=1.0, p0=1.0, theta0=(0.5, 0.1))
    rls.st.est = torch.tensor([[1.2, -0.3], [-0.1, 0.0], [0.9, 0.05]])
    a, b = rls.control_model()
    assert torch.allclose(a, torch.tensor([0.9999, 0.0, 0.9]))
    assert torch.allclose(b, torch.tensor([1e-4, 1e-4, 0.05]))
    assert torch.equal(rls.theta, torch.tensor([[1.2, -0.3], [-0.1, 0.0], [0.9, 0.05]]))


def _desired_poles(tc: float, zeta: float) -> np.ndarray:
    s = np.roots([1.0, 2.0 * zeta / tc, 1.0 / tc**2])
    return np.exp(s * TS)


def _match(p: np.ndarray, q: np.ndarray) -> float:
    """Max distance between two pole pairs, best pairing."""
    d1 = max(abs(p[0] - q[0]), abs(p[1] - q[1]))
    d2 = max(abs(p[0] - q[1]), abs(p[1] - q[0]))
    return min(d1, d2)


@pytest.mark.parametrize(("tc", "zeta"), [(1.0, 0.5), (1.0, 0.7), (0.5, 1.3), (2.0, 2.0)])
def test_pole_placement_places_poles(tc: float, zeta: float) -> None:
    taus = torch.tensor([1.5, 1.7, 2.0, 2.5, 5.0], dtype=torch.float64)
    a, b = plant(taus)
    kp, ki = pole_placement_pi(a, b, TS, cl_time_constant=tc, damping=zeta)
    assert kp.dtype == torch.float64 and kp.shape == (5,)
    want = _desired_poles(tc, zeta)
    for i in range(5):
        ai, bi, kpi, kii = (float(v[i]) for v in (a, b, kp, ki))
        poly = [1.0, bi * (kpi + kii * TS) - 1.0 - ai, ai - bi * kpi]
        got = np.roots(poly)
        assert _match(got, want) < 1e-8, (got, want)
        # independent check: closed-loop state matrix of the simulated law, state [y_k, I_{k-1}]
        M = np.array([[ai - bi * (kpi + kii * TS), bi * kii], [-TS, 1.0]])
        assert _match(np.linalg.eigvals(M), want) < 1e-8


def test_pole_placement_critical_damping_and_tensor_args() -> None:
    """zeta = 1: double pole (np.roots is only sqrt(eps)-accurate there, so also check coeffs)."""
    a, b = plant(torch.tensor([1.5, 2.5], dtype=torch.float64))
    kp, ki = pole_placement_pi(a, b, TS, cl_time_constant=1.0, damping=1.0)
    z = np.exp(-TS)
    for i in range(2):
        ai, bi, kpi, kii = (float(v[i]) for v in (a, b, kp, ki))
        c1, c2 = bi * (kpi + kii * TS) - 1.0 - ai, ai - bi * kpi
        assert abs(c1 - (-2 * z)) < 1e-12 and abs(c2 - z * z) < 1e-12
        assert _match(np.roots([1.0, c1, c2]), np.array([z, z])) < 1e-6
    # per-episode design parameters broadcast; float32 in, float32 out
    tc = torch.tensor([1.0, 0.5])
    kp32, ki32 = pole_placement_pi(a.float(), b.float(), TS, cl_time_constant=tc, damping=0.7)
    assert kp32.dtype == torch.float32
    p1, p2 = desired_characteristic(TS, cl_time_constant=tc.double(), damping=0.7)
    assert torch.allclose(ki32.double(), (1 + p1 + p2) / (b * TS), rtol=1e-5)
    assert torch.allclose(kp32.double(), (a - p2) / b, rtol=1e-5, atol=1e-5)


def test_self_tuning_loop_tracks_step() -> None:
    """True plant + RLS + pole-placement PI (I clamp +-10, u clip [0, 10]), noise-free."""
    taus = torch.tensor([1.5, 1.8, 2.2, 2.5])
    a_true, b_true = (t.float() for t in plant(taus))
    n = taus.numel()
    rls = BatchedRLS(n, forgetting=0.99, p0=100.0, theta0=(0.9, 0.1))
    y = torch.zeros(n)
    integ = torch.zeros(n)
    y_prev = u_prev = None
    errs, ys = [], []
    for k in range(300):
        r = torch.full((n,), 1.0 if k * TS < 5.0 else 2.0)
        if y_prev is not None:
            rls.update(y_prev, u_prev, y)
        a_hat, b_hat = rls.control_model()
        kp, ki = pole_placement_pi(a_hat, b_hat, TS, cl_time_constant=1.0, damping=1.0)
        if k == 50:
            state50 = (y.clone(), integ.clone())
        e = r - y
        integ = (integ + e * TS).clamp(-10.0, 10.0)
        u = (kp * e + ki * integ).clamp(0.0, 10.0)
        errs.append(e)
        ys.append(y)
        y_prev, u_prev = y, u
        y = a_true * y + b_true * u
    err = torch.stack(errs)  # [T, B]
    assert err[-50:].abs().max().item() < 0.02, err[-50:].abs().max(0).values
    # the estimate converged too (certainty equivalence made the design right)
    theta = rls.theta
    assert (theta[:, 0] - a_true).abs().max().item() < 1e-3, theta
    assert (theta[:, 1] - b_true).abs().max().item() < 1e-3, theta
    # the loop responded to the step at t = 5 s (not trivially settled) ...
    assert err[50].min().item() > 0.9
    # ... exactly like the loop designed on the true model: same response from the same state
    kp, ki = pole_placement_pi(a_true, b_true, TS, cl_time_constant=1.0, damping=1.0)
    y, integ = state50
    ideal = []
    for _ in range(50, 300):
        ideal.append(y)
        integ = (integ + (2.0 - y) * TS).clamp(-10.0, 10.0)
        y = a_true * y + b_true * (kp * (2.0 - y) + ki * integ).clamp(0.0, 10.0)
    dev = (torch.stack(ys[50:]) - torch.stack(ideal)).abs().max().item()
    assert dev < 5e-3, dev
