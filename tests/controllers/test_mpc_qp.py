"""MPC QP: fast exact paths against the non-condensed cvxpy reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cps_bench.controllers.mpc_qp import MPCQP, condense
from tests.controllers.qp_faults import corrupt, corrupt_all

A_NOM, B_NOM = 1 - 0.1 / 2.0, 0.1 * 1.5 / 2.0  # a = 0.95, b = 0.075
U_MIN, U_MAX = 0.0, 10.0
ATOL = 1e-6


def nominal(ny: int = 20, nu: int = 5) -> MPCQP:
    return MPCQP([[A_NOM]], [[B_NOM]], [[1.0]], ny=ny, nu=nu, u_min=U_MIN, u_max=U_MAX)


def lifted(ny: int = 20, nu: int = 5) -> MPCQP:
    rng = np.random.default_rng(7)
    A = rng.normal(size=(3, 3))
    A *= 0.9 / np.abs(np.linalg.eigvals(A)).max()
    B, C = rng.normal(size=(3, 1)) * 0.3, rng.normal(size=(1, 3))
    return MPCQP(A, B, C, ny=ny, nu=nu, u_min=U_MIN, u_max=U_MAX)


def cases(n_cases: int, n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)

    def log_uniform(lo: float, hi: float) -> np.ndarray:
        return np.exp(rng.uniform(np.log(lo), np.log(hi), n_cases))

    return {
        "x0": rng.uniform(-1.0, 12.0, (n_cases, n)),
        "r": rng.uniform(0.0, 4.0, n_cases),
        "u_prev": rng.uniform(U_MIN, U_MAX, n_cases),
        "w_y": log_uniform(0.1, 100.0),
        "w_du": log_uniform(0.01, 10.0),
    }


def case(c: dict[str, np.ndarray], i: int) -> tuple:
    return tuple(c[k][i] for k in ("x0", "r", "u_prev", "w_y", "w_du"))


def check_against_cvxpy(qp: MPCQP, c: dict[str, np.ndarray]) -> np.ndarray:
    """Asserts fast/clarabel/batch == cvxpy; returns the reference sequences."""
    refs = []
    for i in range(len(c["r"])):
        ref, ok = qp.solve_cvxpy(*case(c, i))
        assert ok
        for name, solve in (("fast", qp.solve_fast), ("clarabel", qp.solve_clarabel)):
            u, ok = solve(*case(c, i))
            assert ok, name
            np.testing.assert_allclose(u, ref, rtol=0, atol=ATOL, err_msg=f"{name} case {i}")
        refs.append(ref)
    refs = np.array(refs)
    batch = [torch.as_tensor(c[k]) for k in ("x0", "r", "u_prev", "w_y", "w_du")]
    u0, ok = qp.solve_batch(*batch)
    assert ok.dtype == torch.bool and bool(ok.all())
    assert u0.dtype == torch.float64 and u0.shape == (len(refs),)
    np.testing.assert_allclose(u0.numpy(), refs[:, 0], rtol=0, atol=ATOL)
    assert qp.fallbacks == 0 and qp.clarabel_calls == 0  # the exact paths solved everything
    return refs


def active_fraction(refs: np.ndarray) -> float:
    at_bound = (refs <= U_MIN + 1e-7) | (refs >= U_MAX - 1e-7)
    return float(at_bound.any(axis=1).mean())


def test_cvxpy_problem_is_dpp() -> None:
    assert nominal().cvxpy_problem.is_dpp()
    assert lifted().cvxpy_problem.is_dpp()


def test_condensed_prediction_matches_simulation() -> None:
    qp = lifted(ny=8, nu=3)
    rng = np.random.default_rng(0)
    z0, u = rng.normal(size=3), rng.normal(size=3)
    phi, gamma, _ = condense(qp.A, qp.B, qp.C, 8, 3)
    ys, z = [], z0.copy()
    for i in range(8):
        z = qp.A @ z + qp.B[:, 0] * u[min(i, 2)]
        ys.append(qp.C[0] @ z)
    np.testing.assert_allclose(phi @ z0 + gamma @ u, ys, atol=1e-12)


@pytest.mark.parametrize(("ny", "nu"), [(20, 5), (10, 10)])
def test_nominal_agrees_with_cvxpy(ny: int, nu: int) -> None:
    refs = check_against_cvxpy(nominal(ny, nu), cases(200, 1, seed=ny + nu))
    frac = active_fraction(refs)
    assert 0.2 < frac < 0.95, f"active-bound fraction {frac:.2f}: cases do not mix regimes"
    assert (refs[:, 0] >= U_MAX - 1e-7).any() and (refs[:, 0] <= U_MIN + 1e-7).any()


@pytest.mark.parametrize(("ny", "nu"), [(20, 5), (10, 10)])
def test_lifted_model_agrees_with_cvxpy(ny: int, nu: int) -> None:
    c = cases(50, 3, seed=3)
    c["x0"] = c["x0"] * 0.5 - 2.0
    refs = check_against_cvxpy(lifted(ny, nu), c)
    assert active_fraction(refs) > 0.1


def test_batch_dtypes_and_shapes() -> None:
    qp = nominal()
    c = cases(64, 1, seed=11)
    u64, _ = qp.solve_batch(*(torch.as_tensor(c[k]) for k in ("x0", "r", "u_prev", "w_y", "w_du")))
    args32 = [torch.as_tensor(c[k], dtype=torch.float32) for k in ("x0", "r", "u_prev")]
    w32 = [torch.as_tensor(c[k], dtype=torch.float32) for k in ("w_y", "w_du")]
    u32, ok = qp.solve_batch(args32[0][:, 0], *args32[1:], *w32)  # x0 as [B] for n = 1
    assert u32.dtype == torch.float32 and bool(ok.all())
    np.testing.assert_allclose(u32.double().numpy(), u64.numpy(), atol=1e-4)
    u1, ok1 = qp.solve_batch(
        torch.tensor([[1.0]], dtype=torch.float64), 2.0, 0.5, 1.0, 0.1
    )  # scalars broadcast
    ref, _ = qp.solve_fast(1.0, 2.0, 0.5, 1.0, 0.1)
    assert bool(ok1.all()) and abs(float(u1[0]) - ref[0]) < 1e-12


def test_forced_failure_falls_back_then_reports(monkeypatch: pytest.MonkeyPatch) -> None:
    qp = nominal()
    c = cases(40, 1, seed=5)
    args = [torch.as_tensor(c[k]) for k in ("x0", "r", "u_prev", "w_y", "w_du")]
    good, _ = qp.solve_batch(*args)
    bad = 3

    def corrupt_one(u):
        u = u.clone()
        u[bad] += 0.5  # KKT check must catch this
        return u

    with monkeypatch.context() as mp:
        # Batch result corrupted for one instance: Clarabel rescues it, nothing is lost.
        corrupt(mp, qp, "batch", corrupt_one)
        u0, ok = qp.solve_batch(*args)
        assert bool(ok.all()) and qp.clarabel_calls == 1 and qp.fallbacks == 0
        np.testing.assert_allclose(u0.numpy(), good.numpy(), atol=ATOL)

        # Clarabel corrupted too: that instance is reported, holds u_prev; the others are fine.
        corrupt(mp, qp, "clarabel", lambda u: u + 0.5)
        u0, ok = qp.solve_batch(*args)
        assert not bool(ok[bad]) and int(ok.sum()) == len(ok) - 1
        assert qp.fallbacks == 1 and qp.clarabel_calls == 2
        assert float(u0[bad]) == pytest.approx(np.clip(c["u_prev"][bad], U_MIN, U_MAX))
        mask = torch.arange(len(ok)) != bad
        np.testing.assert_allclose(u0[mask].numpy(), good[mask].numpy(), atol=ATOL)

    with monkeypatch.context() as mp:
        # Single-instance path: NaN from the fast core, then a failing fallback.
        corrupt_all(mp, qp, lambda u: u * np.nan)
        u, ok = qp.solve_fast(*case(c, 0))
        assert not ok and qp.fallbacks == 2 and np.all(u == np.clip(c["u_prev"][0], U_MIN, U_MAX))
        u, ok = qp.solve_clarabel(*case(c, 0))
        assert not ok
    u, ok = qp.solve_fast(*case(c, 0))
    assert ok and np.isfinite(u).all()


def test_clarabel_failure_status_is_reported(monkeypatch: pytest.MonkeyPatch) -> None:
    qp = nominal()

    class Stuck:
        def update(self, **kwargs) -> None:
            pass

        def solve(self):
            return type("Solution", (), {"status": "MaxIterations", "x": [0.0] * 5})()

    monkeypatch.setattr(qp, "_cl", Stuck())
    corrupt(monkeypatch, qp, "fast", lambda u: u + 1.0)
    u, ok = qp.solve_fast(1.0, 1.0, 0.5, 1.0, 1.0)
    assert not ok and qp.fallbacks == 1 and qp.clarabel_calls == 1


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"ny": 5, "nu": 6}, "nu=6 must be <= prediction horizon ny=5"),
        ({"ny": 0, "nu": 1}, "horizons must be integers >= 1"),
        ({"ny": 5, "nu": 0}, "horizons must be integers >= 1"),
        ({"u_min": 1.0, "u_max": 1.0}, "u_min < u_max"),
        ({"u_min": 2.0, "u_max": 1.0}, "u_min < u_max"),
        ({"tol": 0.0}, "tol must be > 0"),
    ],
)
def test_bad_constructor_arguments(kwargs: dict, match: str) -> None:
    full = {"ny": 20, "nu": 5, "u_min": U_MIN, "u_max": U_MAX} | kwargs
    with pytest.raises(ValueError, match=match):
        MPCQP([[A_NOM]], [[B_NOM]], [[1.0]], **full)


def test_bad_shapes() -> None:
    with pytest.raises(ValueError, match=r"need A \(n, n\)"):
        MPCQP(np.eye(2), [[1.0]], [[1.0, 0.0]], ny=5, nu=2, u_min=0.0, u_max=1.0)


@pytest.mark.parametrize(("w_y", "w_du"), [(0.0, 1.0), (1.0, 0.0), (-1.0, 1.0), (np.nan, 1.0)])
def test_bad_weights(w_y: float, w_du: float) -> None:
    qp = nominal()
    for solve in (qp.solve_fast, qp.solve_clarabel, qp.solve_cvxpy):
        with pytest.raises(ValueError, match="weights must be finite and > 0"):
            solve(1.0, 1.0, 0.5, w_y, w_du)
    with pytest.raises(ValueError, match="weights w_y and w_du must be finite and > 0"):
        qp.solve_batch(torch.ones(2, 1), torch.ones(2), torch.ones(2), w_y, torch.full((2,), w_du))


def test_cvxpy_reference_holds_the_input_on_a_non_finite_state() -> None:
    # a NaN measurement is a failed solve on the reference path too (not an exception)
    qp = nominal(5, 2)
    u, ok = qp.solve_cvxpy([float("nan")], 2.0, 3.0, 1.0, 0.1)
    assert not ok and np.array_equal(u, np.full(qp.nu, 3.0))
    u, ok = qp.solve_cvxpy([1.0], 2.0, 3.0, 1.0, 0.1)  # the next finite solve is unaffected
    assert ok and np.isfinite(u).all()


@pytest.mark.parametrize("path", ["fast", "clarabel", "cvxpy"])
def test_every_path_counts_its_failed_solves_in_fallbacks(path: str) -> None:
    # a NaN state cannot be solved on any path: each such solve is one fallback
    qp = nominal(5, 2)
    solve = {"fast": qp.solve_fast, "clarabel": qp.solve_clarabel, "cvxpy": qp.solve_cvxpy}[path]
    for expected in (1, 2):
        u, ok = solve([float("nan")], 2.0, 3.0, 1.0, 0.1)
        assert not ok and qp.fallbacks == expected and np.array_equal(u, np.full(qp.nu, 3.0))
    u, ok = solve([1.0], 2.0, 3.0, 1.0, 0.1)
    assert ok and qp.fallbacks == 2
