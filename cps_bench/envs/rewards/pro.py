"""``reward=pro``: progress, ``r_perf = κ (e_k² - g e_{k+1}²)`` (``g = shaping_gamma``)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from cps_bench.config.base import RewardConfig, finite
from cps_bench.config.registry import REWARDS


@dataclass
class ProRewardConfig(RewardConfig):
    name: str = "pro"
    kappa: float = 10.0

    def __post_init__(self) -> None:
        super().__post_init__()
        finite("reward.kappa", self.kappa)


def pro_reward(e, e_prev, integ, integ_prev, cfg: ProRewardConfig) -> torch.Tensor:
    g = cfg.shaping_gamma  # 1.0: the paper's difference; < 1: potential-based shaping
    return cfg.kappa * (e_prev * e_prev - g * e * e)


REWARDS.register("pro", schema=ProRewardConfig, impl=pro_reward, order=20, color="tab:orange")
