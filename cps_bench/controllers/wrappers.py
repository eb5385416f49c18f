"""The controller wrappers selected by ``controller=pid|mpc|adaptive|koopman``."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from cps_bench.config import (
    AdaptiveControllerConfig,
    Config,
    KoopmanControllerConfig,
    MPCControllerConfig,
    PIDControllerConfig,
)
from cps_bench.controllers.base import ControllerWrapper
from cps_bench.controllers.pid import pid_law, simc_gains


class PIDWrapper(ControllerWrapper):
    """RL-PID (SPEC §5): the action increments the gains, the PID law acts on ``y_meas``.

    ``K_k = clip(K_{k-1} + a_k, K_min, K_max)``, then ``u_k`` from :func:`pid_law`.
    The observation is ``[z (4, normalised), K_p, K_i, K_d (scaled to [0, 1]), s_k]``.
    Gains, integral and derivative state reset per episode; the derivative starts
    from ``e_{-1} = e_0`` (no derivative kick at the first step).

    Args:
        cfg: PID parameters; with ``tuning=simc`` the starting gains come from SIMC on
            the nominal model.
        Ts, K, tau_mean: sampling time and nominal plant (for SIMC).
        u_min, u_max: input bounds.
        num_envs: batch size.
    """

    param_names = ("kp", "ki", "kd")

    def __init__(
        self,
        cfg: PIDControllerConfig,
        *,
        Ts: float,
        K: float,
        tau_mean: float,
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
            init = list(simc_gains(K, tau_mean, theta=Ts, tau_c=cfg.simc_tau_c))
        self.register_buffer("param_low", torch.tensor(cfg.gains_min, dtype=dtype))
        self.register_buffer("param_high", torch.tensor(cfg.gains_max, dtype=dtype))
        self.gains_init = torch.tensor(init, dtype=dtype).clamp(self.param_low, self.param_high)
        B = num_envs
        self.params = self.gains_init.expand(B, 3).clone()
        self.integ = torch.zeros(B, dtype=dtype)
        self.deriv = torch.zeros(B, dtype=dtype)
        self.e_prev = torch.zeros(B, dtype=dtype)
        nominal = (1.0 - Ts / tau_mean, Ts * K / tau_mean)
        self.setup_learning(cfg, init=self.gains_init, driven=[0, 1, 2], nominal=nominal)

    def control(self, e, y_meas, r, action):
        if action is not None:
            self.params = self.action_map.apply(self.params, action)
        cfg = self.cfg
        u, self.integ, self.deriv = pid_law(
            e,
            self.e_prev,
            self.integ,
            self.deriv,
            self.params,
            Ts=self.Ts,
            alpha_d=cfg.alpha_d,
            i_max=cfg.i_max,
            u_min=self.u_min,
            u_max=self.u_max,
        )
        self.e_prev = e
        return u

    def reset_state(self, mask: torch.Tensor, td: TensorDictBase) -> None:
        m = mask.unsqueeze(-1)
        self.params = torch.where(m, self.gains_init, self.params)
        self.integ = torch.where(mask, 0.0, self.integ)
        self.deriv = torch.where(mask, 0.0, self.deriv)
        e0 = td.get(("ref", "r")) - td.get("y_meas")
        self.e_prev = torch.where(mask, e0, self.e_prev)


def make_controller(
    cfg: Config, *, num_envs: int, dtype=torch.float32, draws=None
) -> ControllerWrapper:
    """The wrapper for ``cfg.controller`` (its ``name`` selects the class)."""
    c, p = cfg.controller, cfg.plant
    common = dict(u_min=p.u_min, u_max=p.u_max, num_envs=num_envs, dtype=dtype)
    if isinstance(c, PIDControllerConfig | MPCControllerConfig):
        if isinstance(c, PIDControllerConfig):
            wrapper = PIDWrapper(c, Ts=p.Ts, K=p.K, tau_mean=p.tau_mean, **common)
        else:
            from cps_bench.controllers.mpc import MPCWrapper

            wrapper = MPCWrapper(c, Ts=p.Ts, K=p.K, tau_mean=p.tau_mean, **common)
        # DDPG with algo.obs_norm=sample normalises stored raw observations itself
        wrapper.emit_raw = getattr(cfg.algo, "obs_norm", None) == "sample"
        if cfg.detector.name != "none":  # the agent sees the detector's statistic (obs=extended)
            wrapper.observe_detector()
        return wrapper
    if isinstance(c, AdaptiveControllerConfig):
        from cps_bench.controllers.adaptive_wrapper import AdaptiveWrapper

        return AdaptiveWrapper(c, Ts=p.Ts, **common)
    if isinstance(c, KoopmanControllerConfig):
        from cps_bench.controllers.koopman_wrapper import KoopmanWrapper

        return KoopmanWrapper(c, cfg=cfg, **common)
    raise ValueError(
        f"controller={getattr(c, 'name', c)!r} is not allowed: one of pid, mpc, adaptive, koopman"
    )
