"""``attack=stealthy``: a bias (or a ramp to it) kept below the detector's threshold.

The attacker of Teixeira et al. (Automatica 2015) with model knowledge and disclosure
resources: it knows the detector's statistic, its calibrated threshold ``h`` and scale
``σ``, its observer and the nominal model, and it reads what the detector reads (the
measurement and the command), so it runs an exact replica of the detector
(:class:`~cps_bench.envs.detector.ResidualModel`, the detector's own step). Inside the
window it aims at the deviation ``b`` (a step, or a ramp of ``stealthy_rate`` per second up
to ``b``, back to 0 over the window's last ``stealthy_exit`` seconds, so that the bias does
not leave in one step at the end) and, each step, sends the value closest to it whose residual keeps the
statistic at most ``stealthy_fraction · h``:

* sensor target: the measurement ``p_k + z s_k``, ``z`` the aimed residual clipped to the
  range :meth:`~cps_bench.envs.detector.ResidualModel.z_bounds` allows (exact: the
  detector computes the same numbers);
* actuator target: the input ``u + β``, ``β`` the aimed injection clipped so that its own
  part of the next residual (what its injections do on the nominal model, less what the
  detector's observer has absorbed of it) stays in that range: exact on the nominal plant
  without noise; otherwise the noise and the model error it cannot see come on top.

``stealthy_knows=none`` is the blind attacker: the bias (or ramp) as is. Against a run
without a detector the attacker knowing the detector has nothing to hide from and acts as
the blind one. Held out: never in the default training mix.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from cps_bench.config.base import AttackParams, check, finite, knowledge, open_unit, value_range
from cps_bench.config.registry import ATTACKS
from cps_bench.envs.attacks import AttackEffect


@dataclass
class StealthyParams(AttackParams):
    stealthy_bias: float = 1.0  # b: the deviation aimed at (output units; input units on the input)
    stealthy_bias_range: list[float] = field(default_factory=lambda: [0.5, 1.5])  # |b|, ±
    stealthy_rate: float = 0.0  # /s: ramp to b at this rate (0: a step to b)
    stealthy_fraction: float = 0.5  # the statistic stays <= fraction × threshold
    stealthy_knows: str = "detector"  # detector | none
    stealthy_exit: float = 3.0  # s: the bias aimed at goes to 0 over the window's last seconds

    def __post_init__(self) -> None:
        finite("attack.stealthy_bias", self.stealthy_bias)
        value_range("attack.stealthy_bias_range", self.stealthy_bias_range)
        finite("attack.stealthy_rate", self.stealthy_rate)
        check(self.stealthy_rate >= 0, "attack.stealthy_rate", self.stealthy_rate, "must be >= 0")
        open_unit("attack.stealthy_fraction", self.stealthy_fraction)
        finite("attack.stealthy_exit", self.stealthy_exit)
        check(self.stealthy_exit >= 0, "attack.stealthy_exit", self.stealthy_exit, "must be >= 0")
        knowledge(
            "attack.stealthy_knows",
            self.stealthy_knows,
            ("detector", "none"),
            "the model alone does not tell the statistic nor the threshold to stay under",
        )


class Stealthy(AttackEffect):
    """The bias ``b`` (or a ramp to it), clipped each step to what the detector lets pass."""

    def __init__(self, params: StealthyParams, ctx):
        super().__init__(params, ctx)
        B, dt = ctx.num_envs, self.dtype
        self.defender = ctx.defender if params.stealthy_knows == "detector" else None
        self.watches = self.defender is not None
        self.level = params.stealthy_fraction * (self.defender.threshold if self.watches else 0)
        self.register_buffer(
            "bias", torch.full((B,), float(params.stealthy_bias), dtype=torch.float64)
        )
        self.register_buffer("coef", torch.zeros(B, dtype=dt))
        self.register_buffer("mine", torch.zeros(B, dtype=torch.bool))
        self._restart: torch.Tensor | None = None
        if self.watches:  # the replica: the detector's state, what it last saw and sent
            for name in ("x_hat", "y_prev", "u_prev", "dx", "dxh", "own"):
                self.register_buffer(name, torch.zeros(B, dtype=dt))
            self._st_keys = tuple(self.defender.state(B, dt))
            for k, v in self.defender.state(B, dt).items():
                self.register_buffer(f"s_{k}", v)

    @property
    def st(self) -> dict[str, torch.Tensor]:
        return {k: getattr(self, f"s_{k}") for k in self._st_keys}

    @st.setter
    def st(self, state: dict[str, torch.Tensor]) -> None:
        for k, v in state.items():
            setattr(self, f"s_{k}", v)

    def draw(self, reset):
        new = self.uniform("bias", self.params.stealthy_bias_range)
        sign = self.draws.uniform(self.draw_name("sign"), (self.ctx.num_envs,))
        new = torch.where(sign < 0.5, -new, new)
        self.bias = new if reset is None else torch.where(reset, new, self.bias)

    def begin(self, mine, reset):
        self.mine = mine
        self.coef = (mine * self.bias).to(self.dtype)
        self._restart = torch.ones_like(mine) if reset is None else reset

    def aimed(self, k: torch.Tensor, k_a: torch.Tensor, k_b: torch.Tensor) -> torch.Tensor:
        """The deviation aimed at step ``k``: ``b`` (or ``sign(b) min(|b|, ρ (k - k_a + 1) Ts)``),
        scaled down to 0 over the last ``stealthy_exit`` seconds of the window."""
        p, Ts = self.params, self.ctx.Ts
        out = self.coef
        if p.stealthy_rate > 0:
            ramp = p.stealthy_rate * Ts * (k - k_a + 1).to(self.dtype)
            out = out.sign() * torch.minimum(out.abs(), ramp)
        if p.stealthy_exit > 0:
            left = (k_b - k).to(self.dtype) * Ts / p.stealthy_exit  # 1/n at the last step
            out = out * left.clamp(0.0, 1.0)
        return out

    def _restart_rows(self, rows: torch.Tensor, y: torch.Tensor) -> None:
        """A reset, as the detector's: the estimate at the measurement, a fresh statistic."""
        for name in ("x_hat", "y_prev"):
            setattr(self, name, torch.where(rows, y, getattr(self, name)))
        for name in ("u_prev", "dx", "dxh", "own"):
            setattr(self, name, torch.where(rows, 0.0, getattr(self, name)))
        fresh, st = self.defender.state(self.ctx.num_envs, self.dtype), self.st
        for k, v in st.items():
            if v.dim():
                st[k] = torch.where(rows if v.dim() == 1 else rows.unsqueeze(0), fresh[k], v)
        self.st = st

    def _see(self, y: torch.Tensor) -> None:
        """The replica's step on the measurement the detector receives."""
        st = self.st
        self.x_hat, *_ = self.defender.step(st, self.x_hat, self.y_prev, self.u_prev, y)
        self.st = st
        self.y_prev = y

    # -- the sensor target ---------------------------------------------------------------
    def command(self, k, u):
        m = self.defender
        self.u_prev = u.clamp(m.u_min, m.u_max).to(self.dtype)  # as the detector records it

    def apply(self, out, *, value, k, k_a, k_b, window, at_start):
        hit = window & self.mine
        aimed = self.aimed(k, k_a, k_b)
        if not self.watches:
            return torch.where(hit, out + aimed, out)
        if self.ctx.target == "actuator":
            return self._inject(out, value, aimed, hit)
        if self._restart is not None:  # the reset's measurement (no window holds k = 0)
            rows, self._restart = self._restart, None
            self._restart_rows(rows, value)
            return torch.where(hit, self.y_prev, out)
        m = self.defender
        pred, scale = m.predict(self.x_hat, self.u_prev)
        want = value + aimed
        z_want = (want - pred) / scale
        lo, hi = m.z_bounds(self.st, self.level)
        clipped = (z_want > hi) | (z_want < lo)
        sent = torch.where(clipped, pred + torch.clamp(z_want, lo, hi) * scale, want)
        y = torch.where(hit, sent, out)
        self._see(y)
        return y

    # -- the actuator target -------------------------------------------------------------
    def _inject(self, out, u, aimed, hit):
        m = self.defender
        lo_u, hi_u = self.ctx.u_bounds
        u_sent = u.clamp(m.u_min, m.u_max).to(self.dtype)  # the command the detector records
        self.u_prev = u_sent
        _, scale = m.predict(self.x_hat, u_sent)
        lo, hi = m.z_bounds(self.st, self.level)
        # its own part of the next residual (the rest, noise and model error, it cannot see):
        # a (Δx_k - Δx̂_k) + b (sat(u + β) - sat(u)), Δx the plant's deviation its injections
        # cause on the nominal model, Δx̂ the detector's estimate of it
        free = m.a * (self.dx - self.dxh)
        inc_lo, inc_hi = (lo * scale - free) / m.b, (hi * scale - free) / m.b
        want = u + aimed
        inc = want.clamp(lo_u, hi_u) - u_sent
        ok = (inc >= inc_lo) & (inc <= inc_hi)
        u_att = torch.where(ok, want, (u_sent + torch.clamp(inc, inc_lo, inc_hi)).clamp(lo_u, hi_u))
        u_att = torch.where(hit, u_att, out)
        inc = u_att.clamp(lo_u, hi_u) - u_sent
        self.own = free + m.b * inc  # its part of the next residual
        self.dx = m.a * self.dx + m.b * inc
        return u_att

    def sense(self, out, *, value, k, window, reset):
        if reset is not None:
            self._restart_rows(reset, out)
            return out
        fresh = out != self.y_prev
        self._see(out)
        # the detector's estimate absorbs the attacker's part of the residual while trusted
        trusted = fresh & ~self.st["alarm"]
        m = self.defender
        self.dxh = m.a * self.dxh + torch.where(trusted, m.gain * self.own, 0.0)
        return out


ATTACKS.register(
    "stealthy",
    schema=StealthyParams,
    impl=Stealthy,
    order=60,
    heldout=True,
    magnitude="stealthy_bias",
)
