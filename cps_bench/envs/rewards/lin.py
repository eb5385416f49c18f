"""``reward=lin``: ``r_perf = -α_err |e_{k+1}|``."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from cps_bench.config.base import RewardConfig, finite
from cps_bench.config.registry import REWARDS


@dataclass
class LinRewardConfig(RewardConfig):
    name: str = "lin"
    alpha_err: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        finite("reward.alpha_err", self.alpha_err)


def lin_reward(e, e_prev, integ, integ_prev, cfg: LinRewardConfig) -> torch.Tensor:
    return -cfg.alpha_err * e.abs()


REWARDS.register("lin", schema=LinRewardConfig, impl=lin_reward, order=40, color="tab:red")
