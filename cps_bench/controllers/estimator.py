"""State estimate on ``y_meas``: a steady-state Kalman filter on the nominal model, batched.

A plant whose state is its output (``plant=lpv``, ``plant=tank``: one state, ``C = 1``) needs
no estimator: the MPC starts its prediction from ``x̂ = y_meas``. A plant with more states
(``plant=second_order``) is observed through ``y`` only, so the MPC (and the innovation
feature of ``controller.obs=extended``) runs a Kalman filter on the nominal model
(:class:`~cps_bench.envs.plants.LinearModel`, in deviations from its operating point):

* gain: ``L = P Cᵀ (C P Cᵀ + R)⁻¹`` with ``P`` the a-priori covariance of the discrete
  algebraic Riccati equation ``P = A P Aᵀ - A P Cᵀ (C P Cᵀ + R)⁻¹ C P Aᵀ + Q``,
  ``Q = q I``, ``R = r`` (:func:`kalman_gain`, solved by iterating the Riccati recursion);
* every step: prediction ``x⁻ = A x̂ + B (u_{k-1} - u_op)``, innovation
  ``ν = (y_meas - y_op) - C x⁻``, update ``x̂ = x⁻ + L ν``. A sample that repeats the
  previous one bit for bit (the channel's receiver holding: dropout, delay, DoS) is no new
  measurement: the filter predicts only (``ν = 0``);
* at a reset the estimate is the state at rest with the measured output
  (:meth:`~cps_bench.envs.plants.LinearModel.steady_state`).

With ``q_d`` the filter runs on the model augmented with a constant input disturbance
(:meth:`~cps_bench.envs.plants.LinearModel.with_input_disturbance`, ``Q = diag(q I, q_d)``):
its last state is the estimated load ``d̂`` (0 at a reset), what an offset-free MPC
predicts with.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from cps_bench.envs.plants import LinearModel
from cps_bench.envs.state import FreshOnLoad, register_state


def kalman_gain(
    model: LinearModel,
    *,
    q: float | np.ndarray,
    r: float,
    tol: float = 1e-13,
    max_iter: int = 100_000,
) -> tuple[np.ndarray, np.ndarray]:
    """``(L [n], P [n, n])``: the steady-state filter gain and a-priori covariance.

    ``q`` is the process noise variance of every state, or one per state (``Q = diag(q)``).
    Raises ``ValueError`` if the recursion does not converge (an unobservable unstable mode).

    Examples:
        >>> m = LinearModel([[0.9]], [[0.1]], [[1.0]], Ts=0.1)
        >>> L, P = kalman_gain(m, q=1e-4, r=1e-4)
        >>> round(float(L[0]), 4)
        0.5974
    """
    qs = np.broadcast_to(np.asarray(q, dtype=float), (model.n,))
    if not (bool((qs > 0).all()) and r > 0):
        raise ValueError(f"need q > 0 and r > 0; got q={q}, r={r}")
    A, C = model.A, model.C
    Q = np.diag(qs)
    P = Q.copy()
    for _ in range(max_iter):
        S = float((C @ P @ C.T)[0, 0]) + r
        P_next = A @ P @ A.T - (A @ P @ C.T) @ (C @ P @ A.T) / S + Q
        P_next = 0.5 * (P_next + P_next.T)
        if np.max(np.abs(P_next - P)) <= tol * np.max(np.abs(P)):
            P = P_next
            break
        P = P_next
    else:
        raise ValueError("the Kalman filter's Riccati recursion did not converge")
    L = (P @ C.T)[:, 0] / (float((C @ P @ C.T)[0, 0]) + r)
    return L, P


class KalmanFilter(FreshOnLoad, nn.Module):
    """The steady-state Kalman filter of the module docstring over ``num_envs`` episodes.

    State buffers (in the owner's state dict): ``x`` ``[B, n]`` the estimate in deviations
    from ``x_op``, ``y_prev`` the previous measurement, ``first`` whether the next update is
    the first of the episode.

    Args:
        model: the nominal model.
        q, r: process and measurement noise variances of the design.
        num_envs: batch size.
        dtype: floating dtype.
        q_d: with a value, the filter runs on ``model`` augmented with an input disturbance
            of process noise variance ``q_d`` (:attr:`model` is then the augmented one).
    """

    def __init__(
        self,
        model: LinearModel,
        *,
        q: float,
        r: float,
        num_envs: int,
        dtype=None,
        q_d: float | None = None,
    ):
        super().__init__()
        dtype = dtype or torch.float32
        rest = model.steady_state(model.y_op + 1.0) - model.x_op  # x at rest per unit of y
        qs = np.full(model.n, float(q))
        if q_d is not None:  # the load starts at 0, the state at rest
            model, rest, qs = model.with_input_disturbance(), np.append(rest, 0.0), [*qs, q_d]
        L, _ = kalman_gain(model, q=np.asarray(qs), r=r)
        self.model = model
        t = lambda a: torch.as_tensor(np.asarray(a, dtype=float), dtype=dtype)  # noqa: E731
        self.At, self.Bt, self.Ct = t(model.A.T), t(model.B[:, 0]), t(model.C[0])
        self.L = t(L)
        self.u_op, self.y_op = float(model.u_op), float(model.y_op)
        self.rest = t(rest)
        n = model.n
        self.st = register_state(
            self,
            x=torch.zeros(num_envs, n, dtype=dtype),
            y_prev=torch.zeros(num_envs, dtype=dtype),
            first=torch.ones(num_envs, dtype=torch.bool),
        )

    def reset(self, mask: torch.Tensor, y_meas: torch.Tensor) -> None:
        """Start the masked episodes at rest with output ``y_meas``."""
        st = self.st
        x0 = (y_meas - self.y_op).unsqueeze(-1) * self.rest
        st.x = torch.where(mask.unsqueeze(-1), x0, st.x)
        st.y_prev = torch.where(mask, y_meas, st.y_prev)
        st.first = st.first | mask

    def update(self, y_meas: torch.Tensor, u_prev: torch.Tensor) -> torch.Tensor:
        """One predict/update with ``y_meas`` and the input applied at ``k-1``; the innovation ``ν``."""
        st = self.st
        pred = st.x @ self.At + (u_prev - self.u_op).unsqueeze(-1) * self.Bt
        pred = torch.where(st.first.unsqueeze(-1), st.x, pred)
        fresh = (y_meas != st.y_prev) | st.first
        nu = torch.where(fresh, (y_meas - self.y_op) - pred @ self.Ct, 0.0)
        st.x = pred + nu.unsqueeze(-1) * self.L
        st.y_prev = y_meas
        st.first = torch.zeros_like(st.first)
        return nu

    def estimate(self) -> torch.Tensor:
        """``x̂`` in deviations from the operating point, ``[B, n]``."""
        return self.st.x
