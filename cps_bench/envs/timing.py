"""The attack window of each episode: fixed, or drawn at every reset.

``attack.timing=random`` (the default): at each reset every episode draws its own onset
``o ~ U[attack.onset_min, attack.onset_max]`` and duration
``d ~ U[attack.duration_min, attack.duration_max]`` (fractions of the episode) from the
environment's generator, and its window is ``k_a = round(o N)``, ``k_b = round((o + d) N)``
(at least one step). ``attack.timing=fixed``: every episode has the window
``[round(attack.start N), round(attack.end N))`` and nothing is drawn (the paper's 50–70 %).
The windows are buffers, part of the environment's state.
"""

from __future__ import annotations

import torch
from torch import nn

from cps_bench.config.base import TIMINGS, attack_window
from cps_bench.envs.draws import Draws
from cps_bench.envs.state import FreshOnLoad


class AttackTiming(FreshOnLoad, nn.Module):
    """Per-episode attack windows ``[k_a, k_b)`` in steps (buffers ``k_a``, ``k_b``, [B]).

    Args:
        cfg: the attack config (``timing``, ``start``/``end``, ``onset_*``, ``duration_*``).
        n_steps: episode length N.
        num_envs: batch size B.
        draws: the environment's source of randomness.
    """

    def __init__(self, cfg, *, n_steps: int, num_envs: int, draws: Draws):
        super().__init__()
        if cfg.timing not in TIMINGS:
            raise ValueError(f"attack.timing={cfg.timing!r}: one of {', '.join(TIMINGS)}")
        self.random = cfg.timing == "random"
        self.n_steps = int(n_steps)
        self.num_envs = int(num_envs)
        self.draws = draws
        self.onset = (float(cfg.onset_min), float(cfg.onset_max))
        self.duration = (float(cfg.duration_min), float(cfg.duration_max))
        k_a, k_b = attack_window(cfg.start, cfg.end, n_steps)
        self.register_buffer("k_a", torch.full((self.num_envs,), k_a, dtype=torch.int64))
        self.register_buffer("k_b", torch.full((self.num_envs,), k_b, dtype=torch.int64))

    def set_rows(self, rows: slice, cfg) -> None:
        """Episodes ``rows`` take ``cfg``'s window parameters (several scenarios in one env).

        The onset and duration ranges become per-episode float64 tensors; the arithmetic of
        :meth:`draw` on them is the same float64 arithmetic as on the scalars.
        """
        B = self.num_envs
        for attr, lo, hi in (("onset", cfg.onset_min, cfg.onset_max),
                             ("duration", cfg.duration_min, cfg.duration_max)):  # fmt: skip
            cur = getattr(self, attr)
            if not isinstance(cur[0], torch.Tensor):
                cur = tuple(torch.full((B,), v, dtype=torch.float64) for v in cur)
            cur[0][rows], cur[1][rows] = float(lo), float(hi)
            setattr(self, attr, cur)
        k_a, k_b = attack_window(cfg.start, cfg.end, self.n_steps)
        self.k_a[rows], self.k_b[rows] = k_a, k_b

    def draw(self) -> tuple[torch.Tensor, torch.Tensor]:
        """New windows for the whole batch: onset draws first, then duration draws."""
        B, N = self.num_envs, self.n_steps
        u_on = self.draws.uniform("timing.onset", (B,)).double()
        u_du = self.draws.uniform("timing.duration", (B,)).double()
        onset = self.onset[0] + (self.onset[1] - self.onset[0]) * u_on
        dur = self.duration[0] + (self.duration[1] - self.duration[0]) * u_du
        k_a = torch.round(onset * N).long()
        k_b = torch.round((onset + dur) * N).long()
        return k_a, torch.clamp(torch.maximum(k_b, k_a + 1), max=N)

    def reset(self, mask: torch.Tensor | None = None) -> None:
        """Draw the windows of the episodes that restart (``mask``, [B] bool; None = all)."""
        if not self.random:
            return
        k_a, k_b = self.draw()
        if mask is not None:
            k_a = torch.where(mask, k_a, self.k_a)
            k_b = torch.where(mask, k_b, self.k_b)
        self.k_a, self.k_b = k_a, k_b

    def window(self, k: torch.Tensor) -> torch.Tensor:
        """``k_a <= k < k_b`` per episode ([B] bool)."""
        return (k >= self.k_a) & (k < self.k_b)
