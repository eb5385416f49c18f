"""``controller=pid``: the PID law vectorised over the batch, SIMC tuning and the RL-PID wrapper."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase

from cps_bench.config.base import ControllerConfig, box, check
from cps_bench.config.registry import CONTROLLERS
from cps_bench.controllers.base import ControllerWrapper, tunable_from_config
from cps_bench.envs.plants import LinearModel, SIMCModel, simc_model
from cps_bench.envs.state import register_state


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

    Examples:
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


def simc_gains(
    K: float, tau: float, *, theta: float, tau_c: float, tau2: float = 0.0
) -> tuple[float, float, float]:
    """SIMC gains (Skogestad 2003) for ``K e^{-θs}/((τ s + 1)(τ2 s + 1))``: ``(K_p, K_i, K_d)``.

    ``K_c = τ / (K (τ_c + θ))``, ``τ_I = min(τ, 4 (τ_c + θ))``; a first-order model
    (``τ2 = 0``) gives the PI ``(K_c, K_c/τ_I, 0)``. A second-order model adds the derivative
    time ``τ_D = τ2`` of SIMC's series (cascade) PID ``K_c (1 + 1/(τ_I s)) (τ_D s + 1)``,
    written in the parallel form of :func:`pid_law`: ``K_p = K_c (1 + τ_D/τ_I)``,
    ``K_i = K_c/τ_I``, ``K_d = K_c τ_D``.

    Examples:
        >>> [round(g, 4) for g in simc_gains(1.5, 2.0, theta=0.1, tau_c=1.0, tau2=0.5)]
        [1.5152, 0.6061, 0.6061]
    """
    kc = tau / (K * (tau_c + theta))
    tau_i = min(tau, 4.0 * (tau_c + theta))
    if tau2 == 0.0:
        return kc, kc / tau_i, 0.0
    return kc * (1.0 + tau2 / tau_i), kc / tau_i, kc * tau2


@dataclass
class PIDControllerConfig(ControllerConfig):
    """RL-PID / fixed PID (docs/model.md, Controllers)."""

    name: str = "pid"
    # manual (gains_init) | simc (from the nominal model) | tuned (the best constant gains on
    # the training draws, cps_bench/controllers/search.py)
    tuning: str = "manual"
    gains_init: list[float] = field(default_factory=lambda: [1.0, 0.5, 0.05])
    gains_min: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    gains_max: list[float] = field(default_factory=lambda: [10.0, 10.0, 2.0])
    action_scale: list[float] = field(default_factory=lambda: [0.1, 0.1, 0.02])
    alpha_d: float = 0.2
    i_max: float = 10.0
    simc_tau_c: float = 1.0  # SIMC closed-loop time constant (s)
    residual_scale: list[float] = field(default_factory=lambda: [0.7, 0.7, 0.7])
    search_points: int = 7  # tuning=tuned: 7^3 candidates in the first round (three gains)

    def __post_init__(self) -> None:
        self._check_search(("manual", "simc", "tuned"))
        box("gains", self.gains_init, self.gains_min, self.gains_max, 3, "Kp, Ki, Kd")
        self._check_action_scale(3)
        self._check_action_mode(3)
        check(0 < self.alpha_d <= 1, "controller.alpha_d", self.alpha_d, "must be in (0, 1]")
        check(self.i_max > 0, "controller.i_max", self.i_max, "must be > 0")
        check(self.simc_tau_c > 0, "controller.simc_tau_c", self.simc_tau_c, "must be > 0")

    def check_plant(self, plant, model) -> None:
        check(
            self.tuning != "simc" or simc_model(plant) is not None,
            "controller.tuning",
            self.tuning,
            f"plant={plant.name} gives no SIMC model (its class has no simc_model): "
            "use controller.tuning=manual",
        )


class PIDWrapper(ControllerWrapper):
    """RL-PID (docs/model.md, Controllers): the action increments the gains, the PID law acts on ``y_meas``.

    ``K_k = clip(K_{k-1} + a_k, K_min, K_max)``, then ``u_k`` from :func:`pid_law`.
    The observation is ``[z (4, normalised), K_p, K_i, K_d (scaled to [0, 1])]`` (+ the extended
    features with ``controller.obs=extended``, + ``s_k`` with ``controller.obs_clock=true``).
    Gains, integral and derivative state reset per episode; the derivative starts
    from ``e_{-1} = e_0`` (no derivative kick at the first step).

    Args:
        cfg: PID parameters; with ``tuning=simc`` the starting gains come from SIMC on
            the nominal model.
        Ts: sampling time.
        model: the plant's nominal model (the innovation feature).
        simc: the plant's SIMC description (``tuning=simc``).
        u_min, u_max: input bounds.
        num_envs: batch size.
    """

    param_names = ("kp", "ki", "kd")

    def __init__(
        self,
        cfg: PIDControllerConfig,
        *,
        Ts: float,
        model: LinearModel,
        simc: SIMCModel | None,
        u_min: float,
        u_max: float,
        num_envs: int,
        dtype: torch.dtype = torch.float32,
    ):
        super().__init__(
            action_scale=list(cfg.action_scale),
            Ts=Ts,
            u_min=u_min,
            u_max=u_max,
            num_envs=num_envs,
            dtype=dtype,
        )
        self.cfg = cfg
        init = list(cfg.gains_init)
        if cfg.tuning == "simc":
            init = list(
                simc_gains(simc.K, simc.tau1, theta=Ts, tau_c=cfg.simc_tau_c, tau2=simc.tau2)
            )
        self.register_buffer("param_low", torch.tensor(cfg.gains_min, dtype=dtype))
        self.register_buffer("param_high", torch.tensor(cfg.gains_max, dtype=dtype))
        self.gains_init = torch.tensor(init, dtype=dtype).clamp(self.param_low, self.param_high)
        B = num_envs
        register_state(
            self,
            params=self.gains_init.expand(B, 3).clone(),
            integ=torch.zeros(B, dtype=dtype),
            deriv=torch.zeros(B, dtype=dtype),
            e_prev=torch.zeros(B, dtype=dtype),
        )
        self.setup_learning(cfg, init=self.gains_init, driven=[0, 1, 2], nominal=model)

    def control(self, e, y_meas, r, action):
        st = self.st
        if action is not None:
            st.params = self.action_map.apply(st.params, action)
        cfg = self.cfg
        u, st.integ, st.deriv = pid_law(
            e,
            st.e_prev,
            st.integ,
            st.deriv,
            st.params,
            Ts=self.Ts,
            alpha_d=cfg.alpha_d,
            i_max=cfg.i_max,
            u_min=self.u_min,
            u_max=self.u_max,
        )
        st.e_prev = e
        return u

    def reset_state(self, mask: torch.Tensor, td: TensorDictBase) -> None:
        st = self.st
        st.params = torch.where(mask.unsqueeze(-1), self.param_init, st.params)
        st.integ = torch.where(mask, 0.0, st.integ)
        st.deriv = torch.where(mask, 0.0, st.deriv)
        e0 = td.get(("ref", "r")) - td.get("y_meas")
        st.e_prev = torch.where(mask, e0, st.e_prev)

    @classmethod
    def extra(cls, ctx) -> dict:
        return {"simc": simc_model(ctx.cfg.plant)}

    from_config = classmethod(tunable_from_config)


CONTROLLERS.register(
    "pid",
    schema=PIDControllerConfig,
    impl=PIDWrapper.from_config,
    order=10,
    tunable=True,
    style={"color": "tab:gray", "ls": "--"},
    # report labels of the fixed PID with controller.tuning=simc | tuned, baselines of their own
    variants={
        "pid_simc": {"color": "black", "ls": "--"},
        "pid_tuned": {"color": "tab:olive", "ls": "--"},
    },
)
