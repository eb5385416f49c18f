"""``plant=lpv``: the first-order LPV plant of the paper (docs/model.md, Plant)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from cps_bench.config.base import PlantParams, check, finite, one_of
from cps_bench.config.registry import PLANTS
from cps_bench.envs.plants import LinearModel, Plant, SIMCModel
from cps_bench.envs.state import register_state


@dataclass
class PlantConfig(PlantParams):
    """First-order LPV plant (docs/model.md, Plant)."""

    name: str = "lpv"
    Ts: float = 0.1
    K: float = 1.5
    tau_mean: float = 2.0
    tau_std: float = 0.5
    tau_schedule: str = "episode"  # episode | sinusoid
    tau_period: float = 10.0  # T_tau in seconds, for tau_schedule=sinusoid
    u_min: float = 0.0
    u_max: float = 10.0
    x0: float = 0.0

    def __post_init__(self) -> None:
        for k in ("Ts", "K", "tau_mean", "tau_std", "tau_period", "u_min", "u_max", "x0"):
            finite(f"plant.{k}", getattr(self, k))
        self.check_r_range()
        check(self.Ts > 0, "plant.Ts", self.Ts, "must be > 0")
        check(self.tau_std >= 0, "plant.tau_std", self.tau_std, "must be >= 0")
        check(
            self.tau_mean - self.tau_std > self.Ts,
            "plant.tau_mean",
            self.tau_mean,
            f"plant.tau_mean - plant.tau_std must be > plant.Ts={self.Ts} "
            f"(got tau_std={self.tau_std}); else the discretisation is unstable",
        )
        check(self.tau_period > 0, "plant.tau_period", self.tau_period, "must be > 0")
        one_of("plant.tau_schedule", self.tau_schedule, ("episode", "sinusoid"))
        check(
            self.u_min < self.u_max,
            "plant.u_min",
            self.u_min,
            f"must be < plant.u_max={self.u_max}",
        )


class LPVPlant(Plant):
    """``x_{k+1} = (1 - Ts/τ_k) x_k + (Ts K/τ_k) sat(u_k)``, ``y_k = x_k``, batched.

    The action is the plant input ``u`` (shape ``[num_envs, 1]``); it is saturated to
    ``[u_min, u_max]`` before it acts. τ is drawn per episode (``τ̄ + σ_τ ξ``, ξ ~ U[-1, 1])
    or follows ``τ̄ + σ_τ sin(2π k Ts / T_τ + φ)`` with φ per episode. Episodes are
    truncated after ``episode.steps`` steps. ``("plant", "tau")`` is the τ that acts on the
    next input. The other keys: :class:`~cps_bench.envs.plants.Plant`.

    The arguments are :class:`~cps_bench.envs.plants.Plant`'s.

    Examples:
        >>> from cps_bench.config.schema import EpisodeConfig
        >>> env = LPVPlant(PlantConfig(), EpisodeConfig(), num_envs=4)
        >>> env.rollout(3)["next", "plant", "y"].shape
        torch.Size([4, 3])
    """

    def __init__(self, plant: PlantConfig, episode, **kwargs):
        super().__init__(plant, episode, **kwargs)
        B, dtype = self.num_envs, self.dtype
        # per-episode state: buffers replaced at every step (never mutated in place, so
        # tensors handed out in a tensordict stay valid); the generator's state is the
        # module's extra state (the draws are shared by every component of the env)
        self.st = register_state(
            self,
            x=torch.full((B,), float(plant.x0), dtype=dtype),
            k=torch.zeros(B, dtype=torch.int64),
            tau_ep=torch.full((B,), float(plant.tau_mean), dtype=dtype),  # episode draw
            phase=torch.zeros(B, dtype=dtype),  # sinusoid phase
        )
        self._omega = 2.0 * math.pi * plant.Ts / plant.tau_period
        self._make_spec()

    # -- the models --------------------------------------------------------------------------
    @classmethod
    def nominal_model(cls, cfg: PlantConfig) -> LinearModel:
        a, b = 1.0 - cfg.Ts / cfg.tau_mean, cfg.Ts * cfg.K / cfg.tau_mean
        return LinearModel([[a]], [[b]], [[1.0]], Ts=cfg.Ts)

    @classmethod
    def simc_model(cls, cfg: PlantConfig) -> SIMCModel:
        return SIMCModel(cfg.K, cfg.tau_mean)

    def true_model(self) -> dict[str, torch.Tensor]:
        tau = self.tau_at(self.st.k).to(torch.float64)
        B = self.num_envs
        z = torch.zeros(B, dtype=torch.float64)
        return {
            "A": (1.0 - self.cfg.Ts / tau).reshape(B, 1, 1),
            "B": (self.cfg.Ts * self.cfg.K / tau).reshape(B, 1, 1),
            "C": torch.ones(B, 1, 1, dtype=torch.float64),
            "x_op": z.reshape(B, 1),
            "u_op": z,
            "y_op": z.clone(),
        }

    # -- dynamics ----------------------------------------------------------------------------
    def tau_at(self, k: torch.Tensor) -> torch.Tensor:
        """τ_k for every episode at step index ``k`` ([B] int64)."""
        if self.cfg.tau_schedule == "sinusoid":
            return self.cfg.tau_mean + self.cfg.tau_std * torch.sin(
                self._omega * k.to(self.dtype) + self.st.phase
            )
        return self.st.tau_ep

    def time_constant(self) -> torch.Tensor:
        return self.tau_at(self.st.k)

    def output(self) -> torch.Tensor:
        return self.st.x

    def draw_episodes(self, mask: torch.Tensor) -> None:
        B, cfg, st = self.num_envs, self.cfg, self.st
        if cfg.tau_schedule == "sinusoid":
            phase = 2.0 * math.pi * self.draws.uniform("plant.phase", (B,))
            st.phase = torch.where(mask, phase, st.phase)
        else:
            xi = 2.0 * self.draws.uniform("plant.xi", (B,)) - 1.0
            st.tau_ep = torch.where(mask, cfg.tau_mean + cfg.tau_std * xi, st.tau_ep)
        st.x = torch.where(mask, torch.full_like(st.x, cfg.x0), st.x)

    def _coefficients(self, tau: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(1 - Ts/τ, Ts K/τ)``; for ``tau_schedule=episode`` computed once per draw of τ.

        The cache is keyed on the buffer's identity and version (a reset or a load replaces
        it, an in-place change bumps its version), so it always matches the state.
        """
        cfg = self.cfg
        if cfg.tau_schedule == "sinusoid":
            return 1.0 - cfg.Ts / tau, cfg.Ts * cfg.K / tau
        cache = self.__dict__.get("_coef_cache")
        if cache is None or cache[0] is not tau or cache[1] != tau._version:
            cache = (tau, tau._version, 1.0 - cfg.Ts / tau, cfg.Ts * cfg.K / tau)
            self.__dict__["_coef_cache"] = cache
        return cache[2], cache[3]

    def advance(self, u: torch.Tensor) -> None:
        st = self.st
        a, b = self._coefficients(self.tau_at(st.k))
        st.x = a * st.x + b * u


# detector: the residual detector (cps_bench/envs/detector.py) is derived for this plant
PLANTS.register("lpv", schema=PlantConfig, impl=LPVPlant, order=10, detector=True)
