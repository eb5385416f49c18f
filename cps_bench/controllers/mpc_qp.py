"""The MPC quadratic program: a cvxpy reference and fast exact condensed solvers.

Model ``z_{i+1} = A z_i + B u_i``, ``y_i = C z_i``; cost
``sum_{i=1..Ny} w_y (y_i - r)^2 + sum_{i=0..Nu-1} w_du (u_i - u_{i-1})^2`` with move blocking
(``u_i = u_{Nu-1}`` for ``i >= Nu``), ``u_{-1} = u_prev`` and ``u_min <= u_i <= u_max``.

Condensed (``y = Phi z0 + Gamma u``) and divided by ``2 w_y`` the problem is the box QP
``min 1/2 u'Hu + f'u`` with ``H = H1 + rho H2``, ``rho = w_du / w_y``, ``H1 = Gamma'Gamma``,
``H2 = D'D`` and ``f = G z0 - r g1 - rho u_prev e0`` (``G = Gamma'Phi``, ``g1 = Gamma'1``).
The fast paths solve it with a primal-dual active-set method (finite, bounded iterations) whose
result is verified against the KKT conditions; an instance that fails the check goes to Clarabel,
whose result is polished to the exact active-set solution and verified the same way.
"""

from __future__ import annotations

import math
from typing import Any

import clarabel
import numpy as np
import scipy.sparse as sp
import torch

#: Tight Clarabel tolerances, used both directly and through cvxpy.
CLARABEL_TOLS = {
    "tol_gap_abs": 1e-11,
    "tol_gap_rel": 1e-11,
    "tol_feas": 1e-11,
    "tol_ktratio": 1e-9,
    "max_iter": 200,
}


def condense(
    A: np.ndarray, B: np.ndarray, C: np.ndarray, ny: int, nu: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Prediction matrices ``y = Phi z0 + Gamma u`` and the move matrix ``D``.

    ``du = D u - e0 u_prev`` are the input moves; ``y`` stacks ``y_1 .. y_Ny``.

    Args:
        A, B, C: model matrices, shapes (n, n), (n, 1), (1, n).
        ny, nu: prediction and control horizons; inputs are blocked after ``nu - 1``.

    Returns:
        ``Phi`` (ny, n), ``Gamma`` (ny, nu) and ``D`` (nu, nu).
    """
    n = A.shape[0]
    phi = np.empty((ny, n))
    markov = np.empty(ny)  # C A^k B, k = 0..ny-1
    row = C[0].copy()
    for k in range(ny):
        markov[k] = row @ B[:, 0]
        row = row @ A
        phi[k] = row
    gamma_full = np.zeros((ny, ny))
    for i in range(ny):
        gamma_full[i, : i + 1] = markov[i::-1]
    blocking = np.zeros((ny, nu))
    blocking[np.arange(ny), np.minimum(np.arange(ny), nu - 1)] = 1.0
    D = np.eye(nu) - np.eye(nu, k=-1)
    return phi, gamma_full @ blocking, D


def _spd_solve(S: list[list[float]], b: list[float]) -> list[float] | None:
    """Solve ``S x = b`` for a small SPD ``S`` (Gaussian elimination, no pivoting; in place)."""
    m = len(b)
    if m > 4:
        try:
            return np.linalg.solve(np.array(S), np.array(b)).tolist()
        except np.linalg.LinAlgError:
            return None
    for k in range(m):
        p, Sk = S[k][k], S[k]
        if not p > 0:
            return None
        for i in range(k + 1, m):
            li = S[i][k] / p
            Si = S[i]
            for j in range(k + 1, m):
                Si[j] -= li * Sk[j]
            b[i] -= li * b[k]
    x = [0.0] * m
    for k in range(m - 1, -1, -1):
        x[k] = (b[k] - sum(S[k][j] * x[j] for j in range(k + 1, m))) / S[k][k]
    return x


class MPCQP:
    """Box-constrained MPC QP for a linear model with a scalar input and output.

    Args:
        A: state matrix (n, n); a scalar is accepted for n = 1.
        B: input matrix (n, 1).
        C: output matrix (1, n).
        ny: prediction horizon, ``ny >= 1``.
        nu: control horizon, ``1 <= nu <= ny``.
        u_min: lower input bound.
        u_max: upper input bound, ``> u_min``.
        tol: relative KKT tolerance of the exact paths.

    Attributes:
        fallbacks: number of instances for which no accurate solution was found (``ok=False``;
            the returned input is then ``u_prev`` clipped to the bounds).
        clarabel_calls: number of instances the fast paths handed to Clarabel.

    Each path computes a candidate (:meth:`_fast_candidate`, :meth:`_batch_core`,
    :meth:`_polish` after Clarabel) and then verifies it against the KKT conditions; only a
    verified candidate is returned.
    """

    def __init__(
        self,
        A: Any,
        B: Any,
        C: Any,
        *,
        ny: int,
        nu: int,
        u_min: float,
        u_max: float,
        tol: float = 1e-9,
    ) -> None:
        A = np.atleast_2d(np.asarray(A, dtype=float))
        n = A.shape[0]
        B = np.asarray(B, dtype=float).reshape(-1, 1)
        C = np.asarray(C, dtype=float).reshape(1, -1)
        if A.shape != (n, n) or B.shape != (n, 1) or C.shape != (1, n):
            raise ValueError(
                f"need A (n, n), B (n, 1), C (1, n); got {A.shape}, {B.shape}, {C.shape}"
            )
        if not (np.isfinite(A).all() and np.isfinite(B).all() and np.isfinite(C).all()):
            raise ValueError("A, B and C must be finite")
        if int(ny) != ny or int(nu) != nu or ny < 1 or nu < 1:
            raise ValueError(f"horizons must be integers >= 1; got ny={ny}, nu={nu}")
        if nu > ny:
            raise ValueError(f"control horizon nu={nu} must be <= prediction horizon ny={ny}")
        if not (math.isfinite(u_min) and math.isfinite(u_max) and u_min < u_max):
            raise ValueError(f"need finite u_min < u_max; got u_min={u_min}, u_max={u_max}")
        if not tol > 0:
            raise ValueError(f"tol must be > 0; got {tol}")
        self.A, self.B, self.C = A, B, C
        self.n, self.ny, self.nu = n, int(ny), int(nu)
        self.u_min, self.u_max, self.tol = float(u_min), float(u_max), float(tol)
        self.max_iter = 2 * self.nu + 5
        self.fallbacks = 0
        self.clarabel_calls = 0

        self.Phi, self.Gamma, self.D = condense(A, B, C, self.ny, self.nu)
        self.H1 = self.Gamma.T @ self.Gamma
        self.H2 = self.D.T @ self.D
        self.G = self.Gamma.T @ self.Phi
        self.g1 = self.Gamma.sum(axis=0)
        # H1 + rho H2 = V^-T diag(lam + rho) V^-1: the unconstrained solve is two mat-vecs.
        L = np.linalg.cholesky(self.H2)
        Linv = np.linalg.inv(L)
        lam, Q = np.linalg.eigh(Linv @ self.H1 @ Linv.T)
        self._lam = np.maximum(lam, 0.0)
        self._V = Linv.T @ Q
        self._h1n = float(np.abs(self.H1).sum(axis=1).max())
        self._h2n = float(np.abs(self.H2).sum(axis=1).max())
        self._ub = max(abs(self.u_min), abs(self.u_max))
        self._tol_x = self.tol * (1.0 + self._ub)
        self._t = {
            k: torch.as_tensor(v, dtype=torch.float64)
            for k, v in dict(
                H1=self.H1, H2=self.H2, G=self.G, g1=self.g1, lam=self._lam, V=self._V
            ).items()
        }
        self._cvx: tuple[Any, dict[str, Any], Any] | None = None
        self._cl: Any = None
        cols, rows = np.tril_indices(self.nu)  # upper triangle of P in column-major (CSC) order
        self._cl_idx = (rows, cols)

    # ------------------------------------------------------------------ problem data
    @staticmethod
    def _rho(w_y: float, w_du: float) -> float:
        if not (w_y > 0 and w_du > 0 and math.isfinite(w_y) and math.isfinite(w_du)):
            raise ValueError(f"weights must be finite and > 0; got w_y={w_y}, w_du={w_du}")
        return w_du / w_y

    def qp_data(
        self, x0: Any, r: float, u_prev: float, rho: float
    ) -> tuple[np.ndarray, np.ndarray, float]:
        """``(H, f, tol_g)`` of the condensed QP ``min 1/2 u'Hu + f'u`` for ``rho = w_du/w_y``.

        ``tol_g`` is the absolute gradient tolerance of the KKT check.
        """
        f = self.G @ np.asarray(x0, dtype=float).reshape(self.n) - r * self.g1
        f[0] -= rho * u_prev
        fmax = max(map(abs, f.tolist()))
        tol_g = self.tol * (1.0 + fmax + (self._h1n + rho * self._h2n) * self._ub)
        return self.H1 + rho * self.H2, f, tol_g

    def _hold(self, u_prev: float) -> np.ndarray:
        return np.full(self.nu, min(max(float(u_prev), self.u_min), self.u_max))

    # ------------------------------------------------------------------ exact scalar core
    def _kkt_ok(self, H: np.ndarray, f: np.ndarray, u: np.ndarray, tol_g: float) -> bool:
        """KKT conditions of the box QP at ``u`` (gradient recomputed from ``H``, ``f``)."""
        lo, hi, tx = self.u_min, self.u_max, self._tol_x
        for ui, gi in zip(u.tolist(), (H @ u + f).tolist()):
            if ui <= lo + tx:
                if not (ui >= lo - tx and gi >= -tol_g):
                    return False
            elif ui >= hi - tx:
                if not (ui <= hi + tx and gi <= tol_g):
                    return False
            elif not abs(gi) <= tol_g:  # also rejects NaN
                return False
        return True

    def _pdas(
        self, Hi: list[list[float]], uu: list[float], state: list[int], tol_g: float
    ) -> np.ndarray | None:
        """Primal-dual active set on ``H^-1`` (``Hi``) and the unconstrained optimum ``uu``.

        ``state[i]`` is 0 (free), 1 (at u_max) or -1 (at u_min). With the active set ``A`` fixed
        at ``b``, ``mu = (H^-1)_AA^-1 (uu_A - b)``, ``u = uu - (H^-1)_:A mu`` and the gradient is
        ``g_A = -mu``, ``g_F = 0``. Returns the clipped solution, or None if the sets do not
        settle within ``max_iter`` passes.
        """
        lo, hi, tx = self.u_min, self.u_max, self._tol_x
        n = len(uu)
        for _ in range(self.max_iter):
            act = [i for i in range(n) if state[i]]
            u = list(uu)
            mu = [0.0] * n
            if act:
                rhs = [uu[i] - (hi if state[i] > 0 else lo) for i in act]
                m = _spd_solve([[Hi[i][j] for j in act] for i in act], rhs)
                if m is None:
                    return None
                for k in range(n):
                    row = Hi[k]
                    u[k] -= sum(row[j] * mj for j, mj in zip(act, m))
                for i, mi in zip(act, m):
                    u[i], mu[i] = (hi if state[i] > 0 else lo), mi
            new = list(state)
            for k in range(n):
                s, uk = state[k], u[k]
                if s == 0:
                    new[k] = 1 if uk > hi + tx else (-1 if uk < lo - tx else 0)
                elif (s > 0 and mu[k] <= -tol_g) or (s < 0 and mu[k] >= tol_g):
                    new[k] = 0  # multiplier of the wrong sign (g = -mu): release
            if new == state:
                return np.clip(np.array(u), lo, hi)
            state = new
        return None

    def solve_fast(
        self, x0: Any, r: float, u_prev: float, w_y: float, w_du: float
    ) -> tuple[np.ndarray, bool]:
        """Exact single-instance solve; falls back to Clarabel if the KKT check fails.

        Returns:
            ``(u, ok)``: the input sequence (length Nu) and whether it is verified optimal;
            on failure ``u`` holds ``u_prev`` (clipped).
        """
        rho = self._rho(w_y, w_du)
        H, f, tol_g = self.qp_data(x0, r, u_prev, rho)
        u = self._fast_candidate(f, rho, tol_g)
        if u is not None and self._kkt_ok(H, f, u, tol_g):
            return u, True
        self.clarabel_calls += 1
        u, ok = self._clarabel(H, f, tol_g, u_prev)
        self.fallbacks += not ok
        return u, ok

    def _fast_candidate(self, f: np.ndarray, rho: float, tol_g: float) -> np.ndarray | None:
        """The unconstrained optimum, or the active-set solution if it leaves the box."""
        w = 1.0 / (self._lam + rho)
        u = -(self._V @ ((f @ self._V) * w))
        lo, hi, tx = self.u_min, self.u_max, self._tol_x
        ul = u.tolist()
        if min(ul) < lo - tx or max(ul) > hi + tx:
            Hi = ((self._V * w) @ self._V.T).tolist()
            state = [1 if v > hi + tx else (-1 if v < lo - tx else 0) for v in ul]
            return self._pdas(Hi, ul, state, tol_g)
        return u

    # ------------------------------------------------------------------ Clarabel
    def _clarabel(
        self, H: np.ndarray, f: np.ndarray, tol_g: float, u_prev: float
    ) -> tuple[np.ndarray, bool]:
        nu = self.nu
        if self._cl is None:
            rows, cols = self._cl_idx
            P = sp.csc_matrix(
                (H[rows, cols], rows, np.concatenate([[0], np.cumsum(np.arange(1, nu + 1))])),
                shape=(nu, nu),
            )
            Acon = sp.csc_matrix(np.vstack([np.eye(nu), -np.eye(nu)]))
            bcon = np.concatenate([np.full(nu, self.u_max), np.full(nu, -self.u_min)])
            settings = clarabel.DefaultSettings()
            settings.verbose = False
            settings.presolve_enable = False
            settings.input_sparse_dropzeros = False
            for k, v in CLARABEL_TOLS.items():
                setattr(settings, k, v)
            self._cl = clarabel.DefaultSolver(
                P, f, Acon, bcon, [clarabel.NonnegativeConeT(2 * nu)], settings
            )
            if not self._cl.is_data_update_allowed():
                raise RuntimeError("Clarabel refuses data updates; check the settings")
        else:
            self._cl.update(P=H[self._cl_idx], q=f)
        sol = self._cl.solve()
        if sol.status != clarabel.SolverStatus.Solved:
            return self._hold(u_prev), False
        u = self._polish(H, f, np.asarray(sol.x), tol_g)
        if u is None or not self._kkt_ok(H, f, u, tol_g):
            return self._hold(u_prev), False
        return u, True

    def _polish(
        self, H: np.ndarray, f: np.ndarray, x: np.ndarray, tol_g: float
    ) -> np.ndarray | None:
        """The exact solution on the active set of Clarabel's interior-point solution ``x``."""
        near = 1e-6 * (1.0 + self._ub)
        state = [1 if v > self.u_max - near else (-1 if v < self.u_min + near else 0) for v in x]
        Hinv = np.linalg.inv(H)
        return self._pdas(Hinv.tolist(), (-(Hinv @ f)).tolist(), state, tol_g)

    def solve_clarabel(
        self, x0: Any, r: float, u_prev: float, w_y: float, w_du: float
    ) -> tuple[np.ndarray, bool]:
        """Condensed QP with Clarabel's own API (solver built once, then ``update(P=, q=)``).

        The interior-point solution is polished on its active set and KKT-verified.

        Returns:
            ``(u, ok)``; on failure ``u`` holds ``u_prev`` (clipped) and ``ok`` is False.
        """
        rho = self._rho(w_y, w_du)
        H, f, tol_g = self.qp_data(x0, r, u_prev, rho)
        u, ok = self._clarabel(H, f, tol_g, u_prev)
        self.fallbacks += not ok
        return u, ok

    # ------------------------------------------------------------------ cvxpy reference
    @property
    def cvxpy_problem(self) -> Any:
        """The non-condensed DPP problem (built on first use)."""
        if self._cvx is None:
            self._cvx = self._build_cvxpy()
        return self._cvx[0]

    def _build_cvxpy(self) -> tuple[Any, dict[str, Any], Any]:
        import cvxpy as cp

        n, ny, nu = self.n, self.ny, self.nu
        par = {
            "x0": cp.Parameter(n, name="x0"),
            "r": cp.Parameter(name="r"),
            "u_prev": cp.Parameter(name="u_prev"),
            "w_y": cp.Parameter(nonneg=True, name="w_y"),
            "w_du": cp.Parameter(nonneg=True, name="w_du"),
        }
        z = cp.Variable((ny + 1, n), name="z")
        u = cp.Variable(nu, name="u")
        e = cp.Variable(ny, name="e")
        du = cp.Variable(nu, name="du")
        blocking = np.zeros((ny, nu))
        blocking[np.arange(ny), np.minimum(np.arange(ny), nu - 1)] = 1.0
        u_full = blocking @ u
        cons = [
            z[0] == par["x0"],
            z[1:] == z[:-1] @ self.A.T + cp.outer(u_full, self.B[:, 0]),
            e == z[1:] @ self.C[0] - par["r"],
            du[0] == u[0] - par["u_prev"],
            u >= self.u_min,
            u <= self.u_max,
        ]
        if nu > 1:
            cons.append(du[1:] == u[1:] - u[:-1])
        cost = par["w_y"] * cp.sum_squares(e) + par["w_du"] * cp.sum_squares(du)
        return cp.Problem(cp.Minimize(cost), cons), par, u

    def solve_cvxpy(
        self, x0: Any, r: float, u_prev: float, w_y: float, w_du: float
    ) -> tuple[np.ndarray, bool]:
        """Reference: non-condensed DPP problem, re-solved with new parameter values (Clarabel).

        Returns:
            ``(u, ok)``; ``ok`` is True only for status ``optimal``.
        """
        self._rho(w_y, w_du)
        prob = self.cvxpy_problem
        _, par, u = self._cvx
        try:  # a non-finite value is refused by the parameter itself: a failed solve too
            par["x0"].value = np.asarray(x0, dtype=float).reshape(self.n)
            par["r"].value, par["u_prev"].value = float(r), float(u_prev)
            par["w_y"].value, par["w_du"].value = float(w_y), float(w_du)
            prob.solve(solver="CLARABEL", **CLARABEL_TOLS)
        except Exception:  # cvxpy.SolverError and friends
            self.fallbacks += 1
            return self._hold(u_prev), False
        if prob.status != "optimal" or u.value is None:
            self.fallbacks += 1
            return self._hold(u_prev), False
        return np.asarray(u.value, dtype=float).copy(), True

    # ------------------------------------------------------------------ batched torch path
    def solve_batch(
        self, x0: Any, r: Any, u_prev: Any, w_y: Any, w_du: Any
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Exact batched solve (torch, float64 inside); failed instances go to Clarabel.

        Args:
            x0: states [B, n] ([B] accepted for n = 1).
            r, u_prev, w_y, w_du: [B] (or scalars, broadcast).

        Returns:
            ``(u0 [B], ok [B] bool)``, ``u0`` in the dtype of ``x0`` (float64 if not floating).
        """
        x0 = torch.as_tensor(x0)
        out_dtype = x0.dtype if x0.is_floating_point() else torch.float64
        x = x0.to(torch.float64).reshape(x0.shape[0], -1)
        nb = x.shape[0]
        if x.shape[1] != self.n:
            raise ValueError(f"x0 must be [B, {self.n}]; got {tuple(x0.shape)}")

        def vec(v: Any, name: str) -> torch.Tensor:
            t = torch.as_tensor(v, dtype=torch.float64)
            if t.numel() not in (1, nb):
                raise ValueError(f"{name} must have shape [{nb}]; got {tuple(t.shape)}")
            return t.reshape(-1).expand(nb)

        r_, up, wy, wdu = vec(r, "r"), vec(u_prev, "u_prev"), vec(w_y, "w_y"), vec(w_du, "w_du")
        if not bool(((wy > 0) & (wdu > 0) & wy.isfinite() & wdu.isfinite()).all()):
            raise ValueError("weights w_y and w_du must be finite and > 0")
        u, H, f, tol_g = self._batch_core(x, r_, up, wdu / wy)
        ok = self._kkt_batch(H, f, u, tol_g)
        u0 = u[:, 0].clone()
        for i in torch.nonzero(~ok).flatten().tolist():
            self.clarabel_calls += 1
            ui, oki = self._clarabel(H[i].numpy(), f[i].numpy(), float(tol_g[i]), float(up[i]))
            self.fallbacks += not oki
            u0[i], ok[i] = float(ui[0]), oki
        return u0.to(out_dtype), ok

    def _batch_core(
        self, x: torch.Tensor, r: torch.Tensor, up: torch.Tensor, rho: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Candidates ``u`` [B, Nu] (batched active set) and each instance's ``H``, ``f``, ``tol_g``."""
        t, lo, hi, tx = self._t, self.u_min, self.u_max, self._tol_x
        H = t["H1"] + rho[:, None, None] * t["H2"]
        f = x @ t["G"].T - r[:, None] * t["g1"]
        f[:, 0] -= rho * up
        tol_g = self.tol * (1.0 + f.abs().amax(1) + (self._h1n + rho * self._h2n) * self._ub)
        u = -(((f @ t["V"]) / (t["lam"] + rho[:, None])) @ t["V"].T)
        at_hi, at_lo = u > hi + tx, u < lo - tx
        idx = torch.nonzero((at_hi | at_lo).any(1)).flatten()
        eye = torch.eye(self.nu, dtype=torch.float64)
        for _ in range(self.max_iter):
            if idx.numel() == 0:
                break
            Hs, fs, ah, al, tg = H[idx], f[idx], at_hi[idx], at_lo[idx], tol_g[idx, None]
            act = ah | al
            free = ~act
            b = ah.to(torch.float64) * hi + al.to(torch.float64) * lo
            M = Hs * (free[:, :, None] & free[:, None, :]) + eye * act[:, None, :]
            rhs = torch.where(free, -(fs + (Hs @ b[..., None])[..., 0]), b)
            us, info = torch.linalg.solve_ex(M, rhs)
            us = torch.where((info == 0)[:, None], us, torch.nan)
            g = (Hs @ us[..., None])[..., 0] + fs
            new_hi = (ah & (g < tg)) | (free & (us > hi + tx))
            new_lo = (al & (g > -tg)) | (free & (us < lo - tx))
            u[idx] = us
            at_hi[idx], at_lo[idx] = new_hi, new_lo
            changed = ((new_hi ^ ah) | (new_lo ^ al)).any(1)
            idx = idx[changed]
        return u.clamp(lo, hi), H, f, tol_g  # NaN stays NaN

    def _kkt_batch(
        self, H: torch.Tensor, f: torch.Tensor, u: torch.Tensor, tol_g: torch.Tensor
    ) -> torch.Tensor:
        lo, hi, tx = self.u_min, self.u_max, self._tol_x
        g = (H @ u[..., None])[..., 0] + f
        viol = torch.where(u <= lo + tx, -g, torch.where(u >= hi - tx, g, g.abs()))
        good = (viol <= tol_g[:, None]) & (u >= lo - tx) & (u <= hi + tx)
        return good.all(1)
