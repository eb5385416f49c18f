"""``attack=replay``: the measurements of one window length before the attack, played back.

Mo & Sinopoli's replay attack: the attacker records the transmitted values and, inside
the window ``[k_a, k_b)`` of length ``L = k_b - k_a``, replays the one transmitted at
``k - L`` (at step 0 if ``k - L < 0``, which the config rules out for runs that use
replay). Held out: never in the default training mix.
"""

from __future__ import annotations

import torch

from cps_bench.config.registry import ATTACKS
from cps_bench.envs.attacks import AttackEffect


class Replay(AttackEffect):
    """Records every transmitted value at its step; plays back the one ``L`` steps ago."""

    def __init__(self, params, ctx):
        super().__init__(params, ctx)
        self.register_buffer("mine", torch.zeros(ctx.num_envs, dtype=torch.bool))
        self.register_buffer("tape", torch.zeros(ctx.num_envs, ctx.n_steps + 1, dtype=self.dtype))

    def begin(self, mine, reset):
        self.mine = mine

    def apply(self, out, *, value, k, k_a, k_b, window, at_start):
        n = self.tape.shape[1]
        step = k.reshape(-1, 1).clamp(0, n - 1)
        tape = self._buffers["tape"]  # (nn.Module.__setattr__ is slow on the hot path)
        self._buffers["tape"] = tape.scatter(1, step, value.reshape(-1, 1).to(tape.dtype))
        src = (k - (k_b - k_a)).reshape(-1, 1).clamp(0, n - 1)
        played = self.tape.gather(1, src).reshape(value.shape).to(value.dtype)
        return torch.where(window & self.mine, played, out)


ATTACKS.register("replay", impl=Replay, order=50, heldout=True)
