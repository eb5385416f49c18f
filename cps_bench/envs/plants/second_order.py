"""``plant=second_order``: two first-order lags in series, time constants drawn per episode.

Continuous time (docs/model.md, Plants)::

    τ1 ẋ1 = -x1 + K sat(u)        τ2 ẋ2 = -x2 + x1        y = x2

i.e. ``G(s) = K / ((τ1 s + 1)(τ2 s + 1))``, discretised exactly for a zero-order-hold
input (matrix exponential of ``[[A_c, B_c], [0, 0]] Ts``, per episode). Each episode draws
``τ1 = τ̄1 + σ1 ξ1`` and ``τ2 = τ̄2 + σ2 ξ2`` (``ξ ~ U[-1, 1]``); the gain ``K`` is fixed,
so the nominal model has the true steady state. Only ``y`` is measured: the MPC needs a
state estimate (the Kalman filter of :mod:`cps_bench.controllers.estimator`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from cps_bench.config.base import PlantParams, check
from cps_bench.config.registry import PLANTS
from cps_bench.envs.plants import LinearModel, Plant, SIMCModel
from cps_bench.envs.state import register_state


@dataclass
class SecondOrderConfig(PlantParams):
    """Two lags in series (docs/model.md, Plants)."""

    name: str = "second_order"
    Ts: float = 0.1
    K: float = 1.5
    tau1_mean: float = 2.0  # the slow lag (s)
    tau1_std: float = 0.5  # half-width of the per-episode draw
    tau2_mean: float = 0.5  # the fast lag (s)
    tau2_std: float = 0.2
    u_min: float = 0.0
    u_max: float = 10.0

    def __post_init__(self) -> None:
        self.check_common("K", "tau1_mean", "tau1_std", "tau2_mean", "tau2_std")
        check(self.K > 0, "plant.K", self.K, "must be > 0")
        for i in ("1", "2"):
            mean, std = getattr(self, f"tau{i}_mean"), getattr(self, f"tau{i}_std")
            check(std >= 0, f"plant.tau{i}_std", std, "must be >= 0")
            check(
                mean - std > 0,
                f"plant.tau{i}_mean",
                mean,
                f"plant.tau{i}_mean - plant.tau{i}_std must be > 0 (got tau{i}_std={std})",
            )


def zoh(tau1: torch.Tensor, tau2: torch.Tensor, K: float, Ts: float):
    """``(A [B,2,2], B [B,2])``: the exact zero-order-hold discretisation, float64."""
    n = tau1.shape[0]
    M = torch.zeros(n, 3, 3, dtype=torch.float64)
    t1, t2 = tau1.to(torch.float64), tau2.to(torch.float64)
    M[:, 0, 0] = -1.0 / t1
    M[:, 1, 0] = 1.0 / t2
    M[:, 1, 1] = -1.0 / t2
    M[:, 0, 2] = K / t1
    E = torch.linalg.matrix_exp(M * Ts)
    return E[:, :2, :2], E[:, :2, 2]


class SecondOrderPlant(Plant):
    """The two-lag plant of the module docstring, batched; ``("plant", "tau")`` is ``τ1``.

    The arguments are :class:`~cps_bench.envs.plants.Plant`'s.

    Examples:
        >>> from cps_bench.config.schema import EpisodeConfig
        >>> env = SecondOrderPlant(SecondOrderConfig(), EpisodeConfig(), num_envs=2)
        >>> env.rollout(3)["next", "plant", "y"].shape
        torch.Size([2, 3])
    """

    def __init__(self, plant: SecondOrderConfig, episode, **kwargs):
        super().__init__(plant, episode, **kwargs)
        B, dt = self.num_envs, self.dtype
        A, Bd = zoh(
            torch.full((B,), plant.tau1_mean), torch.full((B,), plant.tau2_mean), plant.K, plant.Ts
        )
        self.st = register_state(
            self,
            x=torch.zeros(B, 2, dtype=dt),
            k=torch.zeros(B, dtype=torch.int64),
            tau1=torch.full((B,), float(plant.tau1_mean), dtype=dt),
            tau2=torch.full((B,), float(plant.tau2_mean), dtype=dt),
            At=A.transpose(1, 2).to(dt),  # A transposed: x_{k+1} = x_k A^T + u_k B
            Bd=Bd.to(dt),
        )
        self._make_spec()

    @classmethod
    def nominal_model(cls, cfg: SecondOrderConfig) -> LinearModel:
        one = torch.ones(1, dtype=torch.float64)
        A, B = zoh(cfg.tau1_mean * one, cfg.tau2_mean * one, cfg.K, cfg.Ts)
        return LinearModel(A[0].numpy(), B[0].numpy(), np.array([[0.0, 1.0]]), Ts=cfg.Ts)

    @classmethod
    def simc_model(cls, cfg: SecondOrderConfig) -> SIMCModel:
        return SIMCModel(cfg.K, cfg.tau1_mean, cfg.tau2_mean)

    def true_model(self) -> dict[str, torch.Tensor]:
        B, st = self.num_envs, self.st
        z = torch.zeros(B, dtype=torch.float64)
        return {
            "A": st.At.transpose(1, 2).to(torch.float64),  # the matrices that act, as stored
            "B": st.Bd.to(torch.float64).unsqueeze(-1),
            "C": torch.tensor([[0.0, 1.0]], dtype=torch.float64).expand(B, 1, 2).clone(),
            "x_op": z.new_zeros(B, 2),
            "u_op": z,
            "y_op": z.clone(),
        }

    def time_constant(self) -> torch.Tensor:
        return self.st.tau1

    def output(self) -> torch.Tensor:
        return self.st.x[:, 1]

    def draw_episodes(self, mask: torch.Tensor) -> None:
        B, cfg, st = self.num_envs, self.cfg, self.st
        xi = 2.0 * self.draws.uniform("plant.xi", (B, 2)) - 1.0
        st.tau1 = torch.where(mask, cfg.tau1_mean + cfg.tau1_std * xi[:, 0], st.tau1)
        st.tau2 = torch.where(mask, cfg.tau2_mean + cfg.tau2_std * xi[:, 1], st.tau2)
        A, Bd = zoh(st.tau1, st.tau2, cfg.K, cfg.Ts)
        st.At = torch.where(mask.view(B, 1, 1), A.transpose(1, 2).to(self.dtype), st.At)
        st.Bd = torch.where(mask.view(B, 1), Bd.to(self.dtype), st.Bd)
        st.x = torch.where(mask.view(B, 1), 0.0, st.x)

    def advance(self, u: torch.Tensor) -> None:
        st = self.st
        st.x = torch.bmm(st.x.unsqueeze(1), st.At).squeeze(1) + u.unsqueeze(-1) * st.Bd


PLANTS.register("second_order", schema=SecondOrderConfig, impl=SecondOrderPlant, order=20)
