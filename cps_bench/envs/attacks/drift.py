"""``attack=drift``: a bias growing linearly inside the window, ``ρ (k - k_a) Ts``.

With ``attack.magnitudes=random`` each episode draws ``ρ ~ U(rate_range)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from cps_bench.config.base import AttackParams, finite, value_range
from cps_bench.config.registry import ATTACKS
from cps_bench.envs.attacks import AttackEffect


@dataclass
class DriftParams(AttackParams):
    rate: float = 0.1  # ρ: bias slope (units/s)
    rate_range: list[float] = field(default_factory=lambda: [0.05, 0.2])  # magnitudes=random

    def __post_init__(self) -> None:
        finite("attack.rate", self.rate)
        value_range("attack.rate_range", self.rate_range)


class Drift(AttackEffect):
    """Adds ``ρ (k - k_a) Ts`` inside the window."""

    def __init__(self, params: DriftParams, ctx):
        super().__init__(params, ctx)
        # magnitudes in float64: the nominal coefficient equals the scalar product
        self.register_buffer(
            "rate", torch.full((ctx.num_envs,), float(params.rate), dtype=torch.float64)
        )
        self.register_buffer("coef", torch.zeros(ctx.num_envs, dtype=self.dtype))

    def draw(self, reset):
        new = self.uniform("rate", self.params.rate_range)
        self.rate = new if reset is None else torch.where(reset, new, self.rate)

    def begin(self, mine, reset):
        self.coef = (mine * (self.rate * self.ctx.Ts)).to(self.dtype)

    def apply(self, out, *, value, k, k_a, k_b, window, at_start):
        return torch.where(window, out + self.coef * (k - k_a).to(out.dtype), out)


ATTACKS.register("drift", schema=DriftParams, impl=Drift, order=10, magnitude="rate")
