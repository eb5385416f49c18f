"""Indirect self-tuning regulator: batched RLS identification + pole-placement PI.

The plant is the first-order SISO model ``y_{k+1} = a y_k + b u_k`` (``a = 1 - Ts/tau``,
``b = Ts K / tau``).  :class:`BatchedRLS` estimates ``theta = [a, b]`` online for ``B``
parallel episodes, and :func:`pole_placement_pi` turns the (clamped) estimate into PI gains
by certainty equivalence.  Pure torch, no TorchRL; everything works in the dtype/device given.
"""

from __future__ import annotations

import torch
from torch import nn

from cps_bench.envs.state import FreshOnLoad, register_state

A_MAX = 0.9999  # control model: a in [0, A_MAX] (open-loop stable, non-oscillating)
B_MIN = 1e-4  # control model: b >= B_MIN (correct sign, bounded gains)


class BatchedRLS(FreshOnLoad, nn.Module):
    """Recursive least squares with exponential forgetting, batched over episodes.

    Model ``y_k = a y_{k-1} + b u_{k-1} = phi^T theta`` with ``phi = [y_{k-1}, u_{k-1}]``.
    State: ``theta`` ``[B, 2]`` and covariance ``P`` ``[B, 2, 2]`` (buffers ``est`` and
    ``cov``, in the state dict of the wrapper that holds the estimator). Update::

        K     = P phi / (lambda + phi^T P phi)
        theta = theta + K (y - phi^T theta)
        P     = (P - K phi^T P) / lambda          (then symmetrised)

    Covariance wind-up guard (chosen: *bounded trace*): with ``lambda < 1`` and poor
    excitation (e.g. a settled closed loop, constant ``phi``) ``P`` grows like
    ``lambda^-k`` in the unexcited direction, so the next disturbance would make the
    estimate jump wildly, and in float32 the eigenvalue spread would make ``P`` lose
    positive definiteness. After every update ``P`` is rescaled so that
    ``trace(P) <= max_trace`` (default ``trace(P0) = 2 p0``: the estimator is never more
    uncertain than right after a reset). Rescaling keeps the eigen-directions, so it only
    slows adaptation in directions that carry no information anyway. In addition, a row
    whose update is non-finite (NaN/inf measurement) or whose new ``P`` is not positive
    definite (round-off) keeps its previous ``theta`` and ``P`` (the update is skipped).

    Args:
        batch: number of parallel episodes ``B``.
        forgetting: forgetting factor ``lambda`` in ``(0, 1]`` (1 = ordinary RLS).
        p0: initial covariance ``P0 = p0 I`` (large = little trust in ``theta0``).
        theta0: initial guess ``(a, b)``, also used by :meth:`reset`.
        max_trace: trace bound of ``P``; ``None`` means ``2 * p0``.
        dtype: floating dtype of the state.
        device: device of the state.
    """

    def __init__(
        self,
        batch: int,
        *,
        forgetting: float,
        p0: float,
        theta0: tuple[float, float],
        max_trace: float | None = None,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        if batch < 1:
            raise ValueError(f"batch must be >= 1, got {batch}")
        if not 0.0 < forgetting <= 1.0:
            raise ValueError(f"forgetting must be in (0, 1], got {forgetting}")
        if p0 <= 0:
            raise ValueError(f"p0 must be > 0, got {p0}")
        if len(theta0) != 2:
            raise ValueError(f"theta0 needs 2 numbers (a, b), got {theta0}")
        self.batch = int(batch)
        self.forgetting = float(forgetting)
        self.p0 = float(p0)
        self.max_trace = float(2.0 * p0 if max_trace is None else max_trace)
        if self.max_trace <= 0:
            raise ValueError(f"max_trace must be > 0, got {max_trace}")
        self._theta0 = torch.tensor([float(t) for t in theta0], dtype=dtype, device=device)
        self._P0 = self.p0 * torch.eye(2, dtype=dtype, device=device)
        self.st = register_state(
            self,
            est=self._theta0.expand(self.batch, 2).clone(),
            cov=self._P0.expand(self.batch, 2, 2).clone(),
        )

    @property
    def theta(self) -> torch.Tensor:
        """Raw estimate ``[B, 2]`` (columns ``a``, ``b``); a copy, unclamped."""
        return self.st.est.clone()

    @property
    def P(self) -> torch.Tensor:
        """Covariance ``[B, 2, 2]`` (a copy)."""
        return self.st.cov.clone()

    @property
    def dtype(self) -> torch.dtype:
        return self.st.est.dtype

    @property
    def device(self) -> torch.device:
        return self.st.est.device

    def _row_mask(self, mask: torch.Tensor) -> torch.Tensor:
        mask = torch.as_tensor(mask, device=self.device).to(torch.bool)
        return mask.reshape(self.batch)

    def reset(self, mask: torch.Tensor | None = None) -> None:
        """Reset ``theta`` to ``theta0`` and ``P`` to ``p0 I``.

        Args:
            mask: boolean ``[B]`` (or ``[B, 1]``); only ``True`` rows are reset. ``None`` = all.
        """
        if mask is None:
            self.st.est.copy_(self._theta0.expand(self.batch, 2))
            self.st.cov.copy_(self._P0.expand(self.batch, 2, 2))
            return
        m = self._row_mask(mask)
        self.st.est = torch.where(m[:, None], self._theta0, self.st.est)
        self.st.cov = torch.where(m[:, None, None], self._P0, self.st.cov)

    def update(
        self,
        y_prev: torch.Tensor,
        u_prev: torch.Tensor,
        y: torch.Tensor,
        mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """One RLS step with the sample ``(phi = [y_prev, u_prev], y)``.

        Args:
            y_prev: ``y_{k-1}``, shape ``[B]`` (or ``[B, 1]``).
            u_prev: ``u_{k-1}`` (the input actually applied), same shape.
            y: ``y_k``, same shape.
            mask: optional boolean ``[B]``; ``False`` rows are not updated (e.g. the first
                step of an episode, where there is no previous sample).

        Returns:
            The raw estimate ``theta`` ``[B, 2]`` after the update (a copy).
        """
        dt, dev, n = self.dtype, self.device, self.batch
        y_prev = torch.as_tensor(y_prev, dtype=dt, device=dev).reshape(n)
        u_prev = torch.as_tensor(u_prev, dtype=dt, device=dev).reshape(n)
        y = torch.as_tensor(y, dtype=dt, device=dev).reshape(n)
        lam = self.forgetting
        theta, P = self.st.est, self.st.cov

        phi = torch.stack([y_prev, u_prev], dim=-1)  # [B, 2]
        p_phi = (P @ phi[:, :, None])[:, :, 0]  # [B, 2]
        denom = lam + (phi * p_phi).sum(-1)  # [B], >= lam > 0 for P >= 0
        gain = p_phi / denom[:, None]
        err = y - (phi * theta).sum(-1)
        theta_new = theta + gain * err[:, None]
        # K phi^T P = K (P phi)^T because P is symmetric.
        P_new = (P - gain[:, :, None] * p_phi[:, None, :]) / lam
        P_new = 0.5 * (P_new + P_new.mT)
        trace = P_new.diagonal(dim1=-2, dim2=-1).sum(-1)
        scale = torch.clamp(self.max_trace / trace.clamp_min(torch.finfo(dt).tiny), max=1.0)
        P_new = P_new * scale[:, None, None]

        ok = torch.isfinite(theta_new).all(-1) & torch.isfinite(P_new).flatten(1).all(-1)
        det = P_new[:, 0, 0] * P_new[:, 1, 1] - P_new[:, 0, 1] * P_new[:, 1, 0]
        ok = ok & (P_new[:, 0, 0] > 0) & (det > 0)
        if mask is not None:
            ok = ok & self._row_mask(mask)
        self.st.est = torch.where(ok[:, None], theta_new, theta)
        self.st.cov = torch.where(ok[:, None, None], P_new, P)
        return self.st.est.clone()

    def control_model(
        self, *, a_max: float = A_MAX, b_min: float = B_MIN
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Estimate clamped to a region safe for certainty-equivalence design.

        The raw estimate is not modified. ``a`` is clamped to ``[0, a_max]`` and ``b`` to
        ``[b_min, inf)`` (the plant gain sign is known: more input, more output).

        Args:
            a_max: upper bound of ``a``.
            b_min: lower bound of ``b`` (> 0).

        Returns:
            ``(a, b)``, each ``[B]``.
        """
        a = self.st.est[:, 0].clamp(0.0, a_max)
        b = self.st.est[:, 1].clamp_min(b_min)
        return a, b


def desired_characteristic(
    Ts: float,
    *,
    cl_time_constant: float | torch.Tensor,
    damping: float | torch.Tensor,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Coefficients of the desired discrete polynomial ``z^2 + p1 z + p2``.

    Continuous prototype ``s^2 + 2 zeta w s + w^2`` with ``w = 1 / cl_time_constant``,
    roots ``s = w (-zeta +- sqrt(zeta^2 - 1))`` mapped by ``z = exp(s Ts)``::

        p2 = z1 z2    = exp(-2 zeta w Ts)
        p1 = -(z1+z2) = -2 exp(-zeta w Ts) cos(w Ts sqrt(1 - zeta^2))    zeta < 1
                        -2 exp(-zeta w Ts) cosh(w Ts sqrt(zeta^2 - 1))   zeta >= 1

    Args:
        Ts: sampling time (s).
        cl_time_constant: desired closed-loop time constant ``1 / w`` (s), > 0.
        damping: damping ratio ``zeta`` > 0.
        dtype: dtype of the result when both arguments are Python numbers.
        device: device of the result when both arguments are Python numbers.

    Returns:
        ``(p1, p2)`` tensors (broadcast of the two arguments).
    """
    ref = next((t for t in (cl_time_constant, damping) if isinstance(t, torch.Tensor)), None)
    if ref is not None:
        dtype, device = ref.dtype, ref.device
    tc = torch.as_tensor(cl_time_constant, dtype=dtype, device=device)
    zeta = torch.as_tensor(damping, dtype=dtype, device=device)
    wT = Ts / tc
    disc = zeta * zeta - 1.0
    root = torch.sqrt(disc.abs()) * wT
    c = torch.where(disc >= 0, torch.cosh(root), torch.cos(root))
    p1 = -2.0 * torch.exp(-zeta * wT) * c
    p2 = torch.exp(-2.0 * zeta * wT)
    return p1, p2


def pole_placement_pi(
    a: torch.Tensor,
    b: torch.Tensor,
    Ts: float,
    *,
    cl_time_constant: float | torch.Tensor,
    damping: float | torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Certainty-equivalence PI gains placing both closed-loop poles.

    Control law (the project's PID with ``kd = 0``)::

        e_k = r_k - y_k,   I_k = I_{k-1} + e_k Ts,   u_k = kp e_k + ki I_k

    Derivation. ``I(z) = Ts z / (z - 1) E(z)`` so the controller is
    ``C(z) = kp + ki Ts z / (z - 1) = ((kp + ki Ts) z - kp) / (z - 1)``; the plant is
    ``G(z) = b / (z - a)``. The closed-loop characteristic polynomial
    ``(z - a)(z - 1) + b ((kp + ki Ts) z - kp)`` is::

        z^2 + (b (kp + ki Ts) - 1 - a) z + (a - b kp)

    (the same as ``det(zI - M)`` for the state ``[y_k, I_{k-1}]`` with
    ``M = [[a - b (kp + ki Ts), b ki], [-Ts, 1]]``). Matching it with the desired
    ``z^2 + p1 z + p2`` (:func:`desired_characteristic`) gives::

        kp = (a - p2) / b
        ki = (1 + p1 + p2) / (b Ts)      (1 + p1 + p2 = D(1) > 0 for stable poles)

    Pass a clamped model (:meth:`BatchedRLS.control_model`) so that ``b > 0``. ``kp`` is
    negative when ``a < p2`` (a requested loop slower than the open loop).

    Args:
        a: model pole, ``[B]`` (any shape; broadcast with the design arguments).
        b: model input gain, same shape, > 0.
        Ts: sampling time (s).
        cl_time_constant: desired closed-loop time constant ``1 / w`` (s).
        damping: desired damping ratio ``zeta``.

    Returns:
        ``(kp, ki)`` in the dtype/device of ``a``.
    """
    a = torch.as_tensor(a)
    b = torch.as_tensor(b, dtype=a.dtype, device=a.device)
    tc = torch.as_tensor(cl_time_constant, dtype=a.dtype, device=a.device)
    zeta = torch.as_tensor(damping, dtype=a.dtype, device=a.device)
    p1, p2 = desired_characteristic(Ts, cl_time_constant=tc, damping=zeta)
    kp = (a - p2) / b
    ki = (1.0 + p1 + p2) / (b * Ts)
    return kp, ki
