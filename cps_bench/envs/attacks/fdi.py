"""``attack=fdi``: false-data injection, a constant offset ``b_fdi`` inside the window."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from cps_bench.envs.attacks import AttackEffect
from cps_bench.registry import ATTACKS
from cps_bench.schemas import AttackParams, finite


@dataclass
class FDIParams(AttackParams):
    bias: float = 0.5  # b_fdi: injected offset

    def __post_init__(self) -> None:
        finite("attack.bias", self.bias)


class FDI(AttackEffect):
    """Adds ``b_fdi`` inside the window."""

    def __init__(self, params: FDIParams, ctx):
        super().__init__(params, ctx)
        self.register_buffer("coef", torch.zeros(ctx.num_envs, dtype=self.dtype))

    def begin(self, mine, reset):
        self.coef = mine.to(self.dtype) * self.params.bias

    def apply(self, out, *, value, k, window, at_start):
        return torch.where(window, out + self.coef, out)


ATTACKS.register("fdi", schema=FDIParams, impl=FDI, order=40)
