"""``disturbance.kinds=[walk]``: a slowly varying load, a random walk that returns to 0.

An Ornstein–Uhlenbeck process sampled at ``Ts``: ``w_{k+1} = φ w_k + σ √(1 - φ²) ξ_k`` with
``φ = exp(-Ts / τ_w)`` (``disturbance.walk.tau``, seconds), ``ξ_k ~ N(0, 1)``, from
``w_0 = 0``; ``σ`` (``disturbance.walk.sigma``, output units) is its stationary standard
deviation, ``τ_w`` how slowly it moves.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from cps_bench.config.base import check, finite
from cps_bench.config.registry import DISTURBANCES
from cps_bench.envs.disturbances import DisturbanceKind


@dataclass
class WalkParams:
    sigma: float = 0.15  # stationary standard deviation, output units
    tau: float = 5.0  # correlation time, seconds

    def __post_init__(self) -> None:
        for k in ("sigma", "tau"):
            finite(f"disturbance.walk.{k}", getattr(self, k))
        check(self.sigma >= 0, "disturbance.walk.sigma", self.sigma, "must be >= 0")
        check(self.tau > 0, "disturbance.walk.tau", self.tau, "must be > 0 (seconds)")


class RandomWalk(DisturbanceKind):
    """A mean-reverting random walk (Ornstein–Uhlenbeck), from 0 at the episode's start."""

    def table(self) -> torch.Tensor:
        p, B, N = self.params, self.num_envs, self.n_steps
        phi = math.exp(-self.Ts / p.tau)
        kick = (p.sigma * math.sqrt(1.0 - phi * phi)) * self.normal("xi", (B, N))
        out = torch.zeros(B, N + 1, dtype=torch.float64)
        w = out[:, 0]
        for k in range(N):
            w = phi * w + kick[:, k]
            out[:, k + 1] = w
        return out


DISTURBANCES.register("walk", schema=WalkParams, impl=RandomWalk, order=20)
