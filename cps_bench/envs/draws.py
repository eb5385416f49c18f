"""The single source of randomness of an environment.

Every stochastic component (plant, channel, attacks) asks a :class:`Draws` for its
random numbers, always for the whole batch and in a fixed order, so one seed fixes
a rollout. Tests replace it with a scripted source to feed the same numbers to a
scalar reference implementation.
"""

from __future__ import annotations

import torch


def seed_everything(seed: int) -> None:
    """Seed Python's, numpy's and torch's global generators (the env has its own, in Draws)."""
    import random

    import numpy as np

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


class Draws:
    """Random numbers for the whole batch from one ``torch.Generator``.

    Args:
        seed: initial seed.
        dtype: floating dtype of the draws.
        device: device of the generator and draws.

    Example:
        >>> d = Draws(0)
        >>> d.uniform("channel.drop", (4,)).shape
        torch.Size([4])
    """

    def __init__(self, seed: int = 0, *, dtype: torch.dtype = torch.float32, device="cpu"):
        self.dtype = dtype
        self.device = torch.device(device)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(seed)

    def seed(self, seed: int) -> None:
        self.generator.manual_seed(int(seed))

    def get_state(self) -> torch.Tensor:
        """The generator's state (a uint8 tensor): part of the environment's state dict."""
        return self.generator.get_state()

    def set_state(self, state: torch.Tensor) -> None:
        self.generator.set_state(state.clone())

    def uniform(self, name: str, shape: tuple[int, ...]) -> torch.Tensor:
        """U[0, 1) samples; ``name`` identifies the stream (used by scripted sources)."""
        return torch.rand(shape, generator=self.generator, dtype=self.dtype, device=self.device)

    def normal(self, name: str, shape: tuple[int, ...]) -> torch.Tensor:
        """Standard normal samples."""
        return torch.randn(shape, generator=self.generator, dtype=self.dtype, device=self.device)

    def integers(self, name: str, high: int, shape: tuple[int, ...]) -> torch.Tensor:
        """Integers uniform in ``0 .. high - 1`` (int64)."""
        return torch.randint(
            0, high, shape, generator=self.generator, dtype=torch.int64, device=self.device
        )
