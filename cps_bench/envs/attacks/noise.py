"""``attack=noise``: extra Gaussian noise inside the window, ``N(0, (m σ_n)²)``."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from cps_bench.envs.attacks import AttackEffect
from cps_bench.registry import ATTACKS
from cps_bench.schemas import AttackParams, check, finite


@dataclass
class NoiseParams(AttackParams):
    gain: float = 20.0  # m: std = gain * channel.noise_std

    def __post_init__(self) -> None:
        finite("attack.gain", self.gain)
        check(self.gain >= 0, "attack.gain", self.gain, "must be >= 0")


class Noise(AttackEffect):
    """Adds ``N(0, (m σ_n)²)`` inside the window.

    One normal draw per step for the whole batch whenever ``noise`` is in the episode
    mix (the draws do not depend on which episodes carry it).
    """

    def __init__(self, params: NoiseParams, ctx):
        super().__init__(params, ctx)
        self.scale = params.gain * ctx.noise_std
        self.draws, self.num_envs = ctx.draws, ctx.num_envs
        self.register_buffer("coef", torch.zeros(ctx.num_envs, dtype=self.dtype))

    def begin(self, mine, reset):
        self.coef = mine.to(self.dtype) * self.scale

    def apply(self, out, *, value, k, window, at_start):
        n = self.draws.normal("attack.noise", (self.num_envs,))
        return torch.where(window, out + self.coef * n, out)


ATTACKS.register("noise", schema=NoiseParams, impl=Noise, order=20)
