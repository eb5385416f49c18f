"""``disturbance.kinds=[step]``: unmeasured load steps at random times over the whole episode.

Arrivals form a Poisson process of rate ``λ`` (``disturbance.step.rate``, per second): each
step of the episode holds an arrival with probability ``1 - exp(-λ Ts)``. At an arrival the
load jumps to a new level ``± a`` (either sign with probability 1/2,
``a ~ U[amp_min, amp_max]``, output units) and holds it until the next one; it is 0 before the
first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from cps_bench.config.base import check, finite
from cps_bench.config.registry import DISTURBANCES
from cps_bench.envs.disturbances import DisturbanceKind


@dataclass
class StepParams:
    rate: float = 0.05  # λ: arrivals per second (Poisson)
    amp_min: float = 0.3  # |level| ~ U[amp_min, amp_max], output units
    amp_max: float = 0.6

    def __post_init__(self) -> None:
        for k in ("rate", "amp_min", "amp_max"):
            finite(f"disturbance.step.{k}", getattr(self, k))
            v = getattr(self, k)
            check(v >= 0, f"disturbance.step.{k}", v, "must be >= 0")
        check(
            self.amp_min <= self.amp_max,
            "disturbance.step.amp_min",
            self.amp_min,
            f"must be <= disturbance.step.amp_max={self.amp_max} (the range is empty)",
        )
        check(
            self.rate > 0 or self.amp_max == 0,
            "disturbance.step.rate",
            self.rate,
            f"must be > 0 with a non-zero amplitude (disturbance.step.amp_max={self.amp_max}): "
            "no load step would ever arrive; use disturbance=walk or disturbance=none",
        )


class LoadSteps(DisturbanceKind):
    """Load steps of random sign and amplitude at Poisson arrival times."""

    def table(self) -> torch.Tensor:
        p, B, N = self.params, self.num_envs, self.n_steps
        arrive = self.uniform("arrive", (B, N)) < 1.0 - math.exp(-p.rate * self.Ts)
        amp = p.amp_min + (p.amp_max - p.amp_min) * self.uniform("amp", (B, N))
        level = torch.where(self.uniform("sign", (B, N)) < 0.5, -amp, amp)
        # the level of the latest arrival at or before each step (0 before the first)
        steps = torch.arange(1, N + 1, dtype=torch.int64).expand(B, N)
        last = torch.where(arrive, steps, 0).cummax(dim=1).values  # 1-based, 0: none yet
        padded = torch.cat([torch.zeros(B, 1, dtype=torch.float64), level], dim=1)
        out = padded.gather(1, last)
        return torch.cat([out, out[:, -1:]], dim=1)  # column N: the last load held


DISTURBANCES.register("step", schema=StepParams, impl=LoadSteps, order=10)
