"""``attack=covert``: an input injection hidden by the matching sensor correction.

Smith's covert attack ("A decoupled feedback structure for covertly appropriating networked
control systems", IFAC 2011; the zero-dynamics and covert attacks of Teixeira et al.,
Automatica 2015): the attacker controls both channels and knows the plant model. Inside the
window it adds ``β`` (a step, or a ramp of ``covert_rate`` per second up to ``β``) to the
input and subtracts from the measurement the response of the nominal model to what it
injected,

    Δx_{k+1} = A Δx_k + B (sat(u_k + β_k) - sat(u_k)),   Δx_{k_a} = 0,   y_meas = y - C Δx,

so on a plant equal to its nominal model the defender measures exactly the attack-free
output (the correction is exact only there: the true time constants differ per episode).
The attack stops at ``k_b``: the injection and the correction end together, and what the
plant's deviation has not yet undone shows in the measurement from then on.

``covert_knows=none`` injects without the correction (the blind actuator bias). Acts on the
input: ``attack.target=actuator``. Held out: never in the default training mix.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from cps_bench.config.base import AttackParams, check, finite, knowledge, value_range
from cps_bench.config.registry import ATTACKS
from cps_bench.envs.attacks import AttackEffect


@dataclass
class CovertParams(AttackParams):
    covert_bias: float = 1.0  # β: input injection (input units)
    covert_bias_range: list[float] = field(default_factory=lambda: [0.5, 1.5])  # |β|, ±
    covert_rate: float = 0.0  # /s: ramp to β at this rate (0: a step)
    covert_knows: str = "model"  # model | none

    def __post_init__(self) -> None:
        finite("attack.covert_bias", self.covert_bias)
        value_range("attack.covert_bias_range", self.covert_bias_range)
        finite("attack.covert_rate", self.covert_rate)
        check(self.covert_rate >= 0, "attack.covert_rate", self.covert_rate, "must be >= 0")
        knowledge(
            "attack.covert_knows",
            self.covert_knows,
            ("model", "none"),
            "the correction needs the plant model; the detector adds nothing to hide it",
        )


class Covert(AttackEffect):
    """Injects ``β`` on the input and removes its nominal response from the measurement."""

    def __init__(self, params: CovertParams, ctx):
        super().__init__(params, ctx)
        B = ctx.num_envs
        self.watches = params.covert_knows == "model" and ctx.model is not None
        self.register_buffer(
            "bias", torch.full((B,), float(params.covert_bias), dtype=torch.float64)
        )
        self.register_buffer("coef", torch.zeros(B, dtype=self.dtype))
        self.register_buffer("mine", torch.zeros(B, dtype=torch.bool))
        if self.watches:
            m = ctx.model
            self.A = torch.as_tensor(m.A, dtype=torch.float64)
            self.B = torch.as_tensor(m.B[:, 0], dtype=torch.float64)
            self.C = torch.as_tensor(m.C[0], dtype=torch.float64)
            # Δx: the deviation of the plant's state its injection causes (nominal model)
            self.register_buffer("dx", torch.zeros(B, m.n, dtype=torch.float64))

    def draw(self, reset):
        new = self.uniform("bias", self.params.covert_bias_range)
        sign = self.draws.uniform(self.draw_name("sign"), (self.ctx.num_envs,))
        new = torch.where(sign < 0.5, -new, new)
        self.bias = new if reset is None else torch.where(reset, new, self.bias)

    def begin(self, mine, reset):
        self.mine = mine
        self.coef = (mine * self.bias).to(self.dtype)

    def apply(self, out, *, value, k, k_a, k_b, window, at_start):
        hit = window & self.mine
        rate = self.params.covert_rate
        aimed = self.coef
        if rate > 0:
            ramp = rate * self.ctx.Ts * (k - k_a + 1).to(self.dtype)
            aimed = aimed.sign() * torch.minimum(aimed.abs(), ramp)
        u_att = torch.where(hit, out + aimed, out)
        if self.watches:
            lo, hi = self.ctx.u_bounds
            du = (u_att.double().clamp(lo, hi) - value.double().clamp(lo, hi)) * hit
            dx = torch.where(at_start.unsqueeze(-1), 0.0, self.dx)
            self.dx = dx @ self.A.T + du.unsqueeze(-1) * self.B
        return u_att

    def sense(self, out, *, value, k, window, reset):
        if reset is not None:
            self.dx = torch.where(reset.unsqueeze(-1), 0.0, self.dx)
            return out
        dy = (self.dx @ self.C).to(out.dtype)
        return torch.where(window & self.mine, out - dy, out)


ATTACKS.register(
    "covert",
    schema=CovertParams,
    impl=Covert,
    order=70,
    heldout=True,
    targets=("actuator",),
    magnitude="covert_bias",
)
