"""``reward=lya``: Lyapunov decrease, ``r_perf = κ (V_k - g V_{k+1})``, ``V = e² + λ_I I²``."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from cps_bench.config.base import RewardConfig, finite
from cps_bench.config.registry import REWARDS


@dataclass
class LyaRewardConfig(RewardConfig):
    name: str = "lya"
    kappa: float = 10.0
    lambda_i: float = 0.1

    def __post_init__(self) -> None:
        super().__post_init__()
        finite("reward.kappa", self.kappa)
        finite("reward.lambda_i", self.lambda_i)


def lya_reward(e, e_prev, integ, integ_prev, cfg: LyaRewardConfig) -> torch.Tensor:
    v_prev = e_prev * e_prev + cfg.lambda_i * integ_prev * integ_prev
    v = e * e + cfg.lambda_i * integ * integ
    g = cfg.shaping_gamma  # 1.0: the paper's difference; < 1: potential-based shaping
    return cfg.kappa * (v_prev - v if g == 1.0 else v_prev - g * v)  # 1.0 * v is v


REWARDS.register("lya", schema=LyaRewardConfig, impl=lya_reward, order=30, color="tab:green")
