"""``reward=pro``: progress, ``r_perf = κ (e_k² - e_{k+1}²)``."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from cps_bench.registry import REWARDS
from cps_bench.schemas import RewardConfig, finite


@dataclass
class ProRewardConfig(RewardConfig):
    name: str = "pro"
    kappa: float = 10.0

    def __post_init__(self) -> None:
        super().__post_init__()
        finite("reward.kappa", self.kappa)


def pro_reward(e, e_prev, integ, integ_prev, cfg: ProRewardConfig) -> torch.Tensor:
    return cfg.kappa * (e_prev * e_prev - e * e)


REWARDS.register("pro", schema=ProRewardConfig, impl=pro_reward, order=20, color="tab:orange")
