"""``controller=adaptive``: the adaptive baseline, indirect self-tuning regulator as a controller wrapper.

Every step, recursive least squares with forgetting identifies ``(a, b)`` of
``y_k = a y_{k-1} + b u_{k-1}`` from the measurement and the controller's own previous input;
the PI gains then follow by certainty-equivalence pole placement and the project's PID law
(``kd = 0``) computes ``u_k``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase

from cps_bench.config.base import ControllerConfig, check, warn_once
from cps_bench.config.registry import CONTROLLERS
from cps_bench.controllers.adaptive import BatchedRLS, pole_placement_pi
from cps_bench.controllers.base import BuildContext, ControllerWrapper
from cps_bench.controllers.pid import pid_law
from cps_bench.envs.state import register_state


@dataclass
class AdaptiveControllerConfig(ControllerConfig):
    """Indirect self-tuning regulator (RLS + pole-placement PI), docs/model.md."""

    name: str = "adaptive"
    forgetting: float = 0.99
    p0: float = 100.0  # initial RLS covariance scale
    theta0: list[float] = field(default_factory=lambda: [0.9, 0.1])  # initial (a, b) guess
    cl_time_constant: float = 1.0  # desired closed-loop time constant (s)
    cl_damping: float = 1.0
    i_max: float = 10.0
    gain_max: float = 10.0  # designed kp, ki are clamped to [0, gain_max]
    dead_zone: float = 0.03  # RLS update only when |y_meas_k - y_meas_{k-1}| > dead_zone

    def __post_init__(self) -> None:
        check(
            0 < self.forgetting <= 1, "controller.forgetting", self.forgetting, "must be in (0, 1]"
        )
        check(self.p0 > 0, "controller.p0", self.p0, "must be > 0")
        check(
            len(self.theta0) == 2, "controller.theta0", list(self.theta0), "needs 2 numbers (a, b)"
        )
        check(
            self.cl_time_constant > 0,
            "controller.cl_time_constant",
            self.cl_time_constant,
            "must be > 0",
        )
        check(self.cl_damping > 0, "controller.cl_damping", self.cl_damping, "must be > 0")
        check(self.i_max > 0, "controller.i_max", self.i_max, "must be > 0")
        check(self.gain_max > 0, "controller.gain_max", self.gain_max, "must be > 0")
        check(self.dead_zone >= 0, "controller.dead_zone", self.dead_zone, "must be >= 0")
        self._check_no_action("the adaptive baseline has no learnable parameter")

    def check_plant(self, plant, model) -> None:
        """Runs on every plant; says so where its first-order ARX model does not fit."""
        if model.n > 1:
            warn_once(
                f"controller=adaptive identifies the first-order model y+ = a y + b u; "
                f"plant={plant.name} has {model.n} states, so its pole placement designs for "
                "the wrong structure (docs/plants.md)"
            )
        elif model.is_affine:
            warn_once(
                f"controller=adaptive identifies y+ = a y + b u through the origin; "
                f"plant={plant.name} is nonlinear (an offset and a gain that change with the "
                "operating point), so the estimate follows the operating point (docs/plants.md)"
            )


class AdaptiveWrapper(ControllerWrapper):
    """Self-tuning PI: RLS estimate of ``(a, b)`` → pole-placement gains → PID law.

    At step ``k`` (in this order):

    1. RLS update with ``phi = [y_meas_{k-1}, u_{k-1}]`` and target ``y_meas_k``, where
       ``u_{k-1}`` is the input this controller commanded at the previous step (already
       clipped to ``[u_min, u_max]``, i.e. what the plant saturates it to). The update is
       skipped at the first step of an episode (no previous sample) and whenever
       ``y_meas_k`` repeats ``y_meas_{k-1}`` bit for bit: that is the channel's receiver
       holding its last packet (dropout, delay, DoS), and fitting it would read as
       "the input has no effect" (``b ≈ 0``, hence maximal gains; on the lossy channel this
       gave a ``u = u_max`` kick right after the start, when the first packets are late).
       With sensor noise a fresh packet never repeats exactly; on the ideal channel a
       repeat only happens at an exact steady state, which carries no new information.
    2. ``(kp, ki) = pole_placement_pi(control_model())`` for the desired closed loop
       (``cl_time_constant``, ``cl_damping``), each clamped to ``[0, gain_max]`` so that a
       poor early estimate cannot command absurd inputs.
    3. ``u_k`` from :func:`pid_law` with ``kd = 0`` (anti-windup ``i_max``, output clip).

    Excitation: nothing is injected. The estimate is informed by the closed-loop transients
    (the start of the episode from ``y = 0`` and the reference step); once the loop settles
    ``phi`` is nearly constant and the estimate only drifts along the unexcited direction,
    which the RLS trace bound keeps small, so the gains stay put. On the ideal channel two
    informative samples essentially fix ``(a, b)``.

    The RLS state is float64 (it is tiny); per-episode state (estimate, covariance,
    integral, previous sample) resets with the episode. ``params`` are the gains in force,
    ``(kp, ki, kd=0)``, scaled for the observation by ``[0, 0, 0] .. [gain_max, gain_max, 2]``.
    There is no learnable parameter: the action is a one-dimensional dummy that is ignored.

    Args:
        cfg: adaptive parameters (forgetting, ``p0``, ``theta0``, design, ``i_max``).
        Ts: sampling time.
        u_min, u_max: input bounds.
        num_envs: batch size.
        dtype: floating dtype.

    Examples:
        >>> from cps_bench.config.schema import load
        >>> from cps_bench.controllers.assembly import make_env
        >>> env = make_env(load(["controller=adaptive", "channel=ideal"]), 2)
        >>> env.rollout(50)["next", "controller", "params"].shape
        torch.Size([2, 50, 3])
    """

    param_names = ("kp", "ki", "kd")

    def __init__(
        self,
        cfg: AdaptiveControllerConfig,
        *,
        Ts: float,
        u_min: float,
        u_max: float,
        num_envs: int,
        dtype: torch.dtype = torch.float32,
    ):
        super().__init__(
            action_scale=[], Ts=Ts, u_min=u_min, u_max=u_max, num_envs=num_envs, dtype=dtype
        )
        self.cfg = cfg
        B = self.num_envs
        gmax = float(cfg.gain_max)
        self.register_buffer("param_low", torch.zeros(3, dtype=dtype))
        self.register_buffer("param_high", torch.tensor([gmax, gmax, 2.0], dtype=dtype))
        self.rls = BatchedRLS(
            B,
            forgetting=cfg.forgetting,
            p0=cfg.p0,
            theta0=(float(cfg.theta0[0]), float(cfg.theta0[1])),
            dtype=torch.float64,
        )
        self.gains_init = self._design()[0]  # the gains of theta0 (rows identical)
        register_state(
            self,
            params=self.gains_init.expand(B, 3).clone(),
            integ=torch.zeros(B, dtype=dtype),
            y_prev=torch.zeros(B, dtype=dtype),
            has_prev=torch.zeros(B, dtype=torch.bool),
        )
        self._zeros = torch.zeros(B, dtype=dtype)

    def _design(self) -> torch.Tensor:
        """Gains ``[B, 3]`` (kd = 0) for the current (clamped) estimate."""
        a, b = self.rls.control_model()
        kp, ki = pole_placement_pi(
            a, b, self.Ts, cl_time_constant=self.cfg.cl_time_constant, damping=self.cfg.cl_damping
        )
        gmax = float(self.cfg.gain_max)
        kp, ki = kp.clamp(0.0, gmax), ki.clamp(0.0, gmax)
        return torch.stack((kp, ki, torch.zeros_like(kp)), -1).to(self.dtype)

    @property
    def theta(self) -> torch.Tensor:
        """Raw RLS estimate ``[B, 2]`` = ``(a, b)`` (float64 copy)."""
        return self.rls.theta

    def control(self, e, y_meas, r, action):
        # st.u is u_{k-1}: the base class rotates it after this call. A bit-identical
        # repeat of the measurement is the receiver holding its last packet: no new sample.
        st = self.st
        fresh = st.has_prev & ((y_meas - st.y_prev).abs() > self.cfg.dead_zone)
        self.rls.update(st.y_prev, st.u, y_meas, mask=fresh)
        st.params = self._design()
        z = self._zeros
        u, st.integ, _ = pid_law(
            e,
            e,
            st.integ,
            z,
            st.params,
            Ts=self.Ts,
            alpha_d=1.0,
            i_max=self.cfg.i_max,
            u_min=self.u_min,
            u_max=self.u_max,
        )
        st.y_prev = y_meas.clone()
        st.has_prev = torch.ones_like(st.has_prev)
        return u

    def reset_state(self, mask: torch.Tensor, td: TensorDictBase) -> None:
        st = self.st
        self.rls.reset(mask)
        st.params = torch.where(mask.unsqueeze(-1), self.gains_init, st.params)
        st.integ = torch.where(mask, 0.0, st.integ)
        st.y_prev = torch.where(mask, td.get("y_meas"), st.y_prev)
        st.has_prev = st.has_prev & ~mask

    @classmethod
    def from_config(cls, ctx: BuildContext) -> AdaptiveWrapper:
        return cls(ctx.cfg.controller, Ts=ctx.cfg.plant.Ts, **ctx.bounds)


CONTROLLERS.register(
    "adaptive",
    schema=AdaptiveControllerConfig,
    impl=AdaptiveWrapper.from_config,
    order=30,
    tunable=False,
    style={"color": "tab:purple", "ls": ":"},
)
