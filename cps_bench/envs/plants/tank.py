"""``plant=tank``: a liquid tank with square-root outflow, a nonlinear plant.

Continuous time (Torricelli's law; docs/model.md, Plants)::

    A ḣ = sat(u) - c √max(h, 0)        y = h

with the inflow ``u``, the level ``h``, the cross-section ``A`` and the outlet coefficient
``c`` drawn per episode (``c = c̄ + σ_c ξ``, ``ξ ~ U[-1, 1]``: a valve whose opening varies).
The input is held over a step; the level is integrated by ``substeps`` steps of RK4 per
``Ts`` (and clamped at 0). The gain and time constant depend on the level: at rest at
``h``, ``K(h) = 2√h / c`` and ``τ(h) = 2 A √h / c``.

The controllers design with the model linearised at the operating point ``h_op`` (at rest,
``u_op = c̄ √h_op``), discretised exactly for a held input:
``a = exp(-Ts/τ_op)``, ``b = K_op (1 - a)``, in deviations from ``(h_op, u_op)``. Away from
``h_op`` (the start from an empty tank, the reference's other level) the model is wrong in
gain and speed: that is what the linearisation costs (docs/plants.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from cps_bench.config.base import PlantParams, check
from cps_bench.config.registry import PLANTS
from cps_bench.envs.plants import LinearModel, Plant, SIMCModel
from cps_bench.envs.state import register_state

H_MIN = 1e-3  # level below which the local model is taken at H_MIN (√h has no slope at 0)


@dataclass
class TankConfig(PlantParams):
    """Tank with square-root outflow (docs/model.md, Plants)."""

    name: str = "tank"
    Ts: float = 0.1
    area: float = 1.0  # A, cross-section
    c_mean: float = 1.0  # c̄, outlet coefficient: outflow c √h
    c_std: float = 0.2  # half-width of the per-episode draw of c
    h_op: float = 1.5  # operating point of the linearised model (mid-reference)
    h0: float = 0.0  # initial level
    substeps: int = 10  # RK4 steps per Ts
    u_min: float = 0.0
    u_max: float = 10.0

    def __post_init__(self) -> None:
        self.check_common("area", "c_mean", "c_std", "h_op", "h0")
        check(self.area > 0, "plant.area", self.area, "must be > 0")
        check(self.c_std >= 0, "plant.c_std", self.c_std, "must be >= 0")
        check(
            self.c_mean - self.c_std > 0,
            "plant.c_mean",
            self.c_mean,
            f"plant.c_mean - plant.c_std must be > 0 (got c_std={self.c_std})",
        )
        check(self.h_op > 0, "plant.h_op", self.h_op, "must be > 0 (√h has no slope at 0)")
        check(self.h0 >= 0, "plant.h0", self.h0, "must be >= 0")
        check(1 <= self.substeps <= 1000, "plant.substeps", self.substeps, "must be in 1..1000")
        check(
            self.u_min >= 0,
            "plant.u_min",
            self.u_min,
            "must be >= 0 (the inflow cannot be negative)",
        )


def tank_step(h, u, c, *, area: float, Ts: float, substeps: int):
    """One ``Ts`` of ``A ḣ = u - c √max(h, 0)`` by ``substeps`` RK4 steps, input held."""
    dt = Ts / substeps

    def f(x):
        return (u - c * x.clamp(min=0.0).sqrt()) / area

    for _ in range(substeps):
        k1 = f(h)
        k2 = f(h + 0.5 * dt * k1)
        k3 = f(h + 0.5 * dt * k2)
        k4 = f(h + dt * k3)
        h = (h + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)).clamp(min=0.0)
    return h


def linearised(h: float, c: float, area: float, Ts: float) -> tuple[float, float, float]:
    """``(a, b, u_rest)``: the exact-hold discretisation of the tank linearised at rest at ``h``."""
    h = max(h, H_MIN)
    tau, gain = 2.0 * area * math.sqrt(h) / c, 2.0 * math.sqrt(h) / c
    a = math.exp(-Ts / tau)
    return a, gain * (1.0 - a), c * math.sqrt(h)


class TankPlant(Plant):
    """The tank of the module docstring, batched; ``("plant", "tau")`` is the local ``τ(h)``.

    The arguments are :class:`~cps_bench.envs.plants.Plant`'s.

    Examples:
        >>> from cps_bench.config.schema import EpisodeConfig
        >>> env = TankPlant(TankConfig(), EpisodeConfig(), num_envs=2)
        >>> env.rollout(3)["next", "plant", "y"].shape
        torch.Size([2, 3])
    """

    def __init__(self, plant: TankConfig, episode, **kwargs):
        super().__init__(plant, episode, **kwargs)
        B, dt = self.num_envs, self.dtype
        self.st = register_state(
            self,
            x=torch.full((B,), float(plant.h0), dtype=dt),
            k=torch.zeros(B, dtype=torch.int64),
            c=torch.full((B,), float(plant.c_mean), dtype=dt),
        )
        self._make_spec()

    @classmethod
    def output_range(cls, cfg: TankConfig) -> tuple[float, float]:
        """Levels every episode holds at rest: ``(u / c)²`` with the largest outlet ``c̄ + σ_c``."""
        c = cfg.c_mean + cfg.c_std
        return (cfg.u_min / c) ** 2, (cfg.u_max / c) ** 2

    @classmethod
    def nominal_model(cls, cfg: TankConfig) -> LinearModel:
        a, b, u_op = linearised(cfg.h_op, cfg.c_mean, cfg.area, cfg.Ts)
        return LinearModel(
            [[a]], [[b]], [[1.0]], Ts=cfg.Ts, x_op=[cfg.h_op], u_op=u_op, y_op=cfg.h_op
        )

    @classmethod
    def simc_model(cls, cfg: TankConfig) -> SIMCModel:
        r = math.sqrt(cfg.h_op)
        return SIMCModel(2.0 * r / cfg.c_mean, 2.0 * cfg.area * r / cfg.c_mean)

    def true_model(self) -> dict[str, torch.Tensor]:
        """The linearisation at the current level with the episode's true ``c`` (at rest there)."""
        cfg = self.cfg
        h = self.st.x.to(torch.float64).clamp(min=H_MIN)
        c = self.st.c.to(torch.float64)
        tau, gain = 2.0 * cfg.area * h.sqrt() / c, 2.0 * h.sqrt() / c
        a = torch.exp(-cfg.Ts / tau)
        B = self.num_envs
        return {
            "A": a.reshape(B, 1, 1),
            "B": (gain * (1.0 - a)).reshape(B, 1, 1),
            "C": torch.ones(B, 1, 1, dtype=torch.float64),
            "x_op": h.reshape(B, 1),
            "u_op": c * h.sqrt(),
            "y_op": h.clone(),
        }

    def time_constant(self) -> torch.Tensor:
        return 2.0 * self.cfg.area * self.st.x.clamp(min=H_MIN).sqrt() / self.st.c

    def output(self) -> torch.Tensor:
        return self.st.x

    def draw_episodes(self, mask: torch.Tensor) -> None:
        B, cfg, st = self.num_envs, self.cfg, self.st
        xi = 2.0 * self.draws.uniform("plant.xi", (B,)) - 1.0
        st.c = torch.where(mask, cfg.c_mean + cfg.c_std * xi, st.c)
        st.x = torch.where(mask, torch.full_like(st.x, cfg.h0), st.x)

    def advance(self, u: torch.Tensor) -> None:
        cfg, st = self.cfg, self.st
        st.x = tank_step(st.x, u, st.c, area=cfg.area, Ts=cfg.Ts, substeps=cfg.substeps)


PLANTS.register("tank", schema=TankConfig, impl=TankPlant, order=30)
