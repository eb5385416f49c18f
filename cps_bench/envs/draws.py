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


class GroupedDraws:
    """The :class:`Draws` of several seeds side by side: one batch of ``len(seeds) * per`` episodes.

    The batch is laid out by group: group ``k`` is rows ``k * per .. (k + 1) * per - 1`` and
    draws from its own generator seeded ``seeds[k]``, so every call gives group ``k`` exactly
    the numbers ``Draws(seeds[k])`` gives a ``per``-episode environment for the same call
    sequence (each call asks every group for shape ``(per, ...)``, in group order). Every
    call must ask for the whole batch, batch first (``shape[0] == len(seeds) * per``), as
    every component does; any other shape is refused.

    Args:
        seeds: the seed of each group (the seed of that group's single-seed environment).
        per: episodes per group.
        dtype: floating dtype of the draws.
        device: device of the generators and draws.

    Example:
        >>> d = GroupedDraws([0, 1], 3)
        >>> torch.equal(d.uniform("channel.drop", (6,))[3:], Draws(1).uniform("x", (3,)))
        True
    """

    def __init__(
        self,
        seeds,
        per: int,
        *,
        dtype: torch.dtype = torch.float32,
        device="cpu",
    ):
        self.seeds = [int(s) for s in seeds]
        if not self.seeds:
            raise ValueError("seeds must name at least one seed; got []")
        if int(per) < 1:
            raise ValueError(f"per={per} episodes per group must be >= 1")
        self.per = int(per)
        self.num_envs = len(self.seeds) * self.per
        self.dtype = dtype
        self.device = torch.device(device)
        self.groups = [Draws(s, dtype=dtype, device=device) for s in self.seeds]

    @property
    def num_groups(self) -> int:
        return len(self.groups)

    def seed(self, seed) -> None:
        """Re-seed every group: ``seed`` is one seed per group (a sequence of ``num_groups``)."""
        if isinstance(seed, int) or len(seed) != self.num_groups:
            raise ValueError(
                f"seed={seed!r}: a grouped env is seeded with one seed per group "
                f"({self.num_groups} ints)"
            )
        for g, s in zip(self.groups, seed):
            g.seed(int(s))
        self.seeds = [int(s) for s in seed]

    def get_state(self) -> torch.Tensor:
        """The generators' states stacked, ``[num_groups, L]`` uint8 (group ``k``'s is row ``k``)."""
        return torch.stack([g.get_state() for g in self.groups])

    def set_state(self, state: torch.Tensor) -> None:
        if state.dim() != 2 or state.shape[0] != self.num_groups:
            raise ValueError(
                f"draws state of shape {tuple(state.shape)}: a grouped env needs "
                f"[{self.num_groups}, L] (one generator state per group)"
            )
        for g, s in zip(self.groups, state):
            g.set_state(s)

    def _per_group(self, name: str, shape: tuple[int, ...]) -> tuple[int, ...]:
        shape = tuple(int(n) for n in shape)
        if not shape or shape[0] != self.num_envs:
            raise ValueError(
                f"draw {name!r} of shape {shape}: a grouped env draws for the whole batch, "
                f"batch first (shape[0] must be {self.num_envs})"
            )
        return (self.per, *shape[1:])

    def uniform(self, name: str, shape: tuple[int, ...]) -> torch.Tensor:
        """U[0, 1) samples, each group's rows from its own generator."""
        sub = self._per_group(name, shape)
        return torch.cat([g.uniform(name, sub) for g in self.groups])

    def normal(self, name: str, shape: tuple[int, ...]) -> torch.Tensor:
        """Standard normal samples, each group's rows from its own generator."""
        sub = self._per_group(name, shape)
        return torch.cat([g.normal(name, sub) for g in self.groups])

    def integers(self, name: str, high: int, shape: tuple[int, ...]) -> torch.Tensor:
        """Integers uniform in ``0 .. high - 1`` (int64), each group's rows from its own generator."""
        sub = self._per_group(name, shape)
        return torch.cat([g.integers(name, high, sub) for g in self.groups])

    def subset(self, groups) -> GroupSubsetDraws:
        """Draws of the groups ``groups`` only (each from its own generator, as here); the
        rows of the other groups are zeros and their generators do not move."""
        return GroupSubsetDraws(self, groups)


class GroupSubsetDraws:
    """What :meth:`GroupedDraws.subset` returns: a draw for the whole batch in which only the
    chosen groups draw (an attack type that draws every step, for the groups that carry it)."""

    def __init__(self, parent: GroupedDraws, groups):
        self.parent = parent
        self.chosen = sorted({int(g) for g in groups})
        bad = [g for g in self.chosen if not 0 <= g < parent.num_groups]
        if bad:
            raise ValueError(f"subset: groups {bad} outside 0..{parent.num_groups - 1}")
        self.dtype, self.device = parent.dtype, parent.device

    def _draw(self, name: str, shape, dtype, one) -> torch.Tensor:
        p = self.parent
        sub = p._per_group(name, shape)
        out = torch.zeros(tuple(int(n) for n in shape), dtype=dtype, device=self.device)
        for g in self.chosen:
            out[g * p.per : (g + 1) * p.per] = one(p.groups[g], sub)
        return out

    def uniform(self, name: str, shape: tuple[int, ...]) -> torch.Tensor:
        return self._draw(name, shape, self.dtype, lambda d, sub: d.uniform(name, sub))

    def normal(self, name: str, shape: tuple[int, ...]) -> torch.Tensor:
        return self._draw(name, shape, self.dtype, lambda d, sub: d.normal(name, sub))

    def integers(self, name: str, high: int, shape: tuple[int, ...]) -> torch.Tensor:
        return self._draw(name, shape, torch.int64, lambda d, sub: d.integers(name, high, sub))
