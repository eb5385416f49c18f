"""``attack=fdi``: false-data injection, a constant offset ``b_fdi`` inside the window."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from cps_bench.config.base import AttackParams, finite, value_range
from cps_bench.config.registry import ATTACKS
from cps_bench.envs.attacks import AttackEffect


@dataclass
class FDIParams(AttackParams):
    bias: float = 0.5  # b_fdi: injected offset
    bias_range: list[float] = field(default_factory=lambda: [0.2, 0.8])  # |b|, either sign

    def __post_init__(self) -> None:
        finite("attack.bias", self.bias)
        value_range("attack.bias_range", self.bias_range)


class FDI(AttackEffect):
    """Adds ``b_fdi`` inside the window.

    With ``attack.magnitudes=random`` each episode draws ``|b| ~ U(bias_range)``, then its
    sign (±1 with probability 1/2).
    """

    def __init__(self, params: FDIParams, ctx):
        super().__init__(params, ctx)
        self.register_buffer(
            "bias", torch.full((ctx.num_envs,), float(params.bias), dtype=torch.float64)
        )
        self.register_buffer("coef", torch.zeros(ctx.num_envs, dtype=self.dtype))

    def draw(self, reset):
        new = self.uniform("bias", self.params.bias_range)
        sign = self.draws.uniform(self.draw_name("sign"), (self.ctx.num_envs,))
        new = torch.where(sign < 0.5, -new, new)
        self.bias = new if reset is None else torch.where(reset, new, self.bias)

    def begin(self, mine, reset):
        self.coef = (mine * self.bias).to(self.dtype)

    def apply(self, out, *, value, k, k_a, k_b, window, at_start):
        return torch.where(window, out + self.coef, out)


ATTACKS.register("fdi", schema=FDIParams, impl=FDI, order=40, magnitude="bias")
