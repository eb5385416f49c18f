"""``reward=exp``: ``r_perf = -(exp(α |e_{k+1}|) - 1)``."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from cps_bench.config.base import RewardConfig, finite
from cps_bench.config.registry import REWARDS


@dataclass
class ExpRewardConfig(RewardConfig):
    name: str = "exp"
    alpha: float = 2.0

    def __post_init__(self) -> None:
        super().__post_init__()
        finite("reward.alpha", self.alpha)


def exp_reward(e, e_prev, integ, integ_prev, cfg: ExpRewardConfig) -> torch.Tensor:
    return -(torch.exp(cfg.alpha * e.abs()) - 1.0)


REWARDS.register("exp", schema=ExpRewardConfig, impl=exp_reward, order=10, color="tab:blue")
