"""``attack=noise``: extra Gaussian noise inside the window, ``N(0, (m σ_n)²)``."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from cps_bench.config.base import AttackParams, check, finite, value_range
from cps_bench.config.registry import ATTACKS
from cps_bench.envs.attacks import AttackEffect


@dataclass
class NoiseParams(AttackParams):
    gain: float = 20.0  # m: std = gain * channel.noise_std
    gain_range: list[float] = field(default_factory=lambda: [10.0, 30.0])  # magnitudes=random

    def __post_init__(self) -> None:
        finite("attack.gain", self.gain)
        check(self.gain >= 0, "attack.gain", self.gain, "must be >= 0")
        value_range("attack.gain_range", self.gain_range)


class Noise(AttackEffect):
    """Adds ``N(0, (m σ_n)²)`` inside the window.

    One normal draw per step for the whole batch whenever ``noise`` is in the episode
    mix (the draws do not depend on which episodes carry it). With
    ``attack.magnitudes=random`` each episode draws ``m ~ U(gain_range)``.
    """

    def __init__(self, params: NoiseParams, ctx):
        super().__init__(params, ctx)
        self.num_envs = ctx.num_envs
        self._noise = self.draw_name("n")
        self.register_buffer(
            "gain", torch.full((ctx.num_envs,), float(params.gain), dtype=torch.float64)
        )
        self.register_buffer("coef", torch.zeros(ctx.num_envs, dtype=self.dtype))

    def draw(self, reset):
        new = self.uniform("gain", self.params.gain_range)
        self.gain = new if reset is None else torch.where(reset, new, self.gain)

    def begin(self, mine, reset):
        self.coef = (mine * (self.gain * self.ctx.noise_std)).to(self.dtype)

    def apply(self, out, *, value, k, k_a, k_b, window, at_start):
        if not self.ctx.in_mix:
            return out
        n = self.draws.normal(self._noise, (self.num_envs,))
        return torch.where(window, out + self.coef * n, out)


ATTACKS.register("noise", schema=NoiseParams, impl=Noise, order=20, magnitude="gain")
