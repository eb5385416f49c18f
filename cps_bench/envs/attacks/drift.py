"""``attack=drift``: a bias growing linearly inside the window, ``ρ (k - k_a) Ts``."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from cps_bench.envs.attacks import AttackEffect
from cps_bench.registry import ATTACKS
from cps_bench.schemas import AttackParams, finite


@dataclass
class DriftParams(AttackParams):
    rate: float = 0.1  # ρ: bias slope (units/s)

    def __post_init__(self) -> None:
        finite("attack.rate", self.rate)


class Drift(AttackEffect):
    """Adds ``ρ (k - k_a) Ts`` inside the window."""

    def __init__(self, params: DriftParams, ctx):
        super().__init__(params, ctx)
        self.slope = params.rate * ctx.Ts
        self.register_buffer("coef", torch.zeros(ctx.num_envs, dtype=self.dtype))

    def begin(self, mine, reset):
        self.coef = mine.to(self.dtype) * self.slope

    def apply(self, out, *, value, k, window, at_start):
        return torch.where(window, out + self.coef * (k - self.k_a).to(out.dtype), out)


ATTACKS.register("drift", schema=DriftParams, impl=Drift, order=10)
