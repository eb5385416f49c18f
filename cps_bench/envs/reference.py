"""Reference schedule and normalised time (docs/model.md, Episode)."""

from __future__ import annotations

import torch


def reference_table(
    n_steps: int, Ts: float, times: list[float], values: list[float], *, dtype=torch.float32
) -> torch.Tensor:
    """Piecewise-constant reference ``r_k`` for ``k = 0 .. n_steps`` (one past the end).

    ``values[i]`` holds from ``times[i]`` (seconds) until the next time.

    Example:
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
