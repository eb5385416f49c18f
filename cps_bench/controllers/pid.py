"""The PID law of SPEC §5, vectorised over the batch, and SIMC tuning."""

from __future__ import annotations

import torch


def pid_law(
    e: torch.Tensor,
    e_prev: torch.Tensor,
    integ: torch.Tensor,
    deriv: torch.Tensor,
    gains: torch.Tensor,
    *,
    Ts: float,
    alpha_d: float,
    i_max: float,
    u_min: float,
    u_max: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step of the PID law with anti-windup clamp and filtered derivative.

    ``I_k = clip(I_{k-1} + e_k Ts, ±I_max)``, ``D_k = (1-α_D) D_{k-1} + α_D (e_k - e_{k-1})/Ts``,
    ``u_k = clip(K_p e_k + K_i I_k + K_d D_k, u_min, u_max)``.

    Args:
        e, e_prev: error now and at the previous step, ``[B]``.
        integ, deriv: ``I_{k-1}`` and ``D_{k-1}``, ``[B]``.
        gains: ``[B, 3]`` = ``(K_p, K_i, K_d)``.

    Returns:
        ``(u_k, I_k, D_k)``.

    Example:
        >>> z = torch.zeros(1)
        >>> pid_law(torch.ones(1), z, z, z, torch.tensor([[1.0, 0.5, 0.0]]),
        ...         Ts=0.1, alpha_d=0.2, i_max=10.0, u_min=0.0, u_max=10.0)[0]
        tensor([1.0500])
    """
    integ = (integ + e * Ts).clamp(-i_max, i_max)
    deriv = (1.0 - alpha_d) * deriv + (alpha_d / Ts) * (e - e_prev)
    kp, ki, kd = gains.unbind(-1)
    u = (kp * e + ki * integ + kd * deriv).clamp(u_min, u_max)
    return u, integ, deriv


def simc_gains(K: float, tau: float, *, theta: float, tau_c: float) -> tuple[float, float, float]:
    """SIMC PI gains (Skogestad 2003) for ``K e^{-θs}/(τ s + 1)``: ``(K_p, K_i, 0)``.

    ``K_c = τ / (K (τ_c + θ))``, ``τ_I = min(τ, 4 (τ_c + θ))``, ``K_i = K_c / τ_I``.
    """
    kc = tau / (K * (tau_c + theta))
    tau_i = min(tau, 4.0 * (tau_c + theta))
    return kc, kc / tau_i, 0.0
