"""The reference (setpoint) schedule and normalised time (docs/model.md, Episode).

``episode.reference=paper``: the piecewise-constant schedule ``episode.ref_times`` /
``episode.ref_values`` in every episode (the paper's step from 1 to 2 at 5 s).
``episode.reference=random`` (the default): every episode draws its own schedule at its
reset from the stream ``reference``: a first level and ``episode.ref_changes`` changes at
times uniform over the episode, every level uniform in the plant's ``plant.r_range``.
"""

from __future__ import annotations

import torch
from torch import nn

from cps_bench.envs.state import FreshOnLoad


def reference_table(
    n_steps: int, Ts: float, times: list[float], values: list[float], *, dtype=torch.float32
) -> torch.Tensor:
    """Piecewise-constant reference ``r_k`` for ``k = 0 .. n_steps`` (one past the end).

    ``values[i]`` holds from ``times[i]`` (seconds) until the next time.

    Examples:
        >>> reference_table(4, 1.0, [0.0, 2.0], [1.0, 2.0]).tolist()
        [1.0, 1.0, 2.0, 2.0, 2.0]
    """
    t = torch.arange(n_steps + 1, dtype=torch.float64) * Ts
    # a small tolerance so t = 5.0 s counts as "from 5 s on" despite float rounding of k * Ts
    idx = torch.searchsorted(torch.tensor(times, dtype=torch.float64), t + 1e-9, right=True) - 1
    return torch.tensor(values, dtype=torch.float64)[idx].to(dtype)


def normalised_time(n_steps: int, *, dtype=torch.float32) -> torch.Tensor:
    """``s_k = k / N`` for ``k = 0 .. N``."""
    return torch.arange(n_steps + 1, dtype=dtype) / n_steps


def random_tables(
    draws, *, num_envs: int, n_steps: int, changes: int, low: float, high: float
) -> torch.Tensor:
    """``[B, N + 1]`` float64 schedules: a first level, then ``changes`` changes at steps
    uniform in ``1 .. N - 1``, each level uniform in ``[low, high]`` (stream ``reference``)."""
    B, N = num_envs, n_steps
    levels = low + (high - low) * draws.uniform("reference.levels", (B, changes + 1)).double()
    if changes == 0:
        return levels[:, :1].expand(B, N + 1).clone()
    at = 1 + (draws.uniform("reference.times", (B, changes)).double() * (N - 1)).long()
    k = torch.arange(N + 1, dtype=torch.int64)
    idx = (k.view(1, 1, -1) >= at.unsqueeze(-1)).sum(1)  # changes at or before step k
    return levels.gather(1, idx)


class Reference(FreshOnLoad, nn.Module):
    """Each episode's reference at every step, ``table`` ([B, N + 1], a buffer).

    Args:
        episode: the episode config (``reference``, ``ref_times``/``ref_values``,
            ``ref_changes``).
        r_range: the plant's setpoint range ``[low, high]`` (``reference=random``).
        Ts: sampling time.
        num_envs: batch size.
        draws: the environment's source of randomness.
        dtype: floating dtype.
    """

    def __init__(self, episode, *, r_range, Ts: float, num_envs: int, draws, dtype=torch.float32):
        super().__init__()
        self.random = episode.reference == "random"
        self.n_steps, self.num_envs, self.draws = int(episode.steps), int(num_envs), draws
        self.changes = int(episode.ref_changes)
        self.low, self.high = float(r_range[0]), float(r_range[1])
        paper = reference_table(
            self.n_steps, Ts, list(episode.ref_times), list(episode.ref_values), dtype=dtype
        )
        self.register_buffer("table", paper.expand(self.num_envs, -1).clone())

    def reset(self, mask: torch.Tensor) -> None:
        """Draw the schedules of the masked episodes ([B] bool; ``reference=random``)."""
        if not self.random:
            return
        new = random_tables(
            self.draws,
            num_envs=self.num_envs,
            n_steps=self.n_steps,
            changes=self.changes,
            low=self.low,
            high=self.high,
        ).to(self.table.dtype)
        self.table = torch.where(mask.unsqueeze(-1), new, self.table)

    def at(self, k: torch.Tensor) -> torch.Tensor:
        """``r_k`` of every episode at its step ``k`` ([B] int64, clamped to ``N``)."""
        return self.table.gather(1, k.clamp(max=self.n_steps).unsqueeze(-1)).squeeze(-1)
