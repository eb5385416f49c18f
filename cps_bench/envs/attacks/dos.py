"""``attack=dos``: denial of service, the value transmitted at ``k_a`` is held."""

from __future__ import annotations

import torch

from cps_bench.config.registry import ATTACKS
from cps_bench.envs.attacks import AttackEffect


class DoS(AttackEffect):
    """Holds the value of step ``k_a`` for the whole window."""

    def __init__(self, params, ctx):
        super().__init__(params, ctx)
        self.register_buffer("mine", torch.zeros(ctx.num_envs, dtype=torch.bool))
        self.register_buffer("hold", torch.zeros(ctx.num_envs, dtype=self.dtype))

    def begin(self, mine, reset):
        self.mine = mine

    def apply(self, out, *, value, k, k_a, k_b, window, at_start):
        # the buffer dict directly: nn.Module.__setattr__ costs microseconds on the hot path
        hold = self._buffers["hold"] = torch.where(at_start, value, self._buffers["hold"])
        return torch.where(window & self.mine, hold, out)


ATTACKS.register("dos", impl=DoS, order=30)
