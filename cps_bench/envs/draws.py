"""The randomness of an environment: one random stream per component.

Every stochastic component (plant, channel, attack timing, each attack type, each
disturbance, the reference) asks a :class:`Draws` for its random numbers, always for the
whole batch and in a fixed order. A draw is named ``"<stream>.<what>"`` (``"channel.drop"``,
``"attack.fdi.bias"``) and comes from the generator of its stream (``"channel"``,
``"attack.fdi"``), seeded from the run's seed and the stream's name alone
(:func:`stream_seed`): adding or removing a component, or an attack type, changes no other
component's draws. Tests replace the source with a scripted one to feed the same numbers
to a scalar reference implementation.
"""

from __future__ import annotations

import hashlib

import torch


def seed_everything(seed: int) -> None:
    """Seed Python's, numpy's and torch's global generators (the env has its own, in Draws)."""
    import random

    import numpy as np

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def stream_seed(seed: int, stream: str) -> int:
    """The seed of stream ``stream`` of a run seeded ``seed``: 63 bits of SHA-256 of both.

    Examples:
        >>> stream_seed(0, "channel") == stream_seed(0, "channel") != stream_seed(1, "channel")
        True
    """
    digest = hashlib.sha256(f"{int(seed)}/{stream}".encode()).digest()
    return int.from_bytes(digest[:8], "little") & (2**63 - 1)


def stream_of(name: str) -> str:
    """The stream of draw ``name``: everything before its last dot (``"attack.fdi.bias"`` ->
    ``"attack.fdi"``)."""
    stream, dot, _ = name.rpartition(".")
    if not dot:
        raise ValueError(f"draw {name!r}: a draw is named '<stream>.<what>' (e.g. 'channel.drop')")
    return stream


class Draws:
    """Random numbers for the whole batch, one ``torch.Generator`` per stream.

    A stream's generator is made on its first draw, seeded :func:`stream_seed` of the seed
    and its name; :meth:`get_state` holds every stream drawn from so far (a stream not yet
    drawn from is in its initial state, which the seed gives again).

    Args:
        seed: the run's seed (of the environment).
        dtype: floating dtype of the draws.
        device: device of the generators and draws.

    Examples:
        >>> d = Draws(0)
        >>> d.uniform("channel.drop", (4,)).shape
        torch.Size([4])
        >>> a = Draws(0).uniform("plant.xi", (3,))
        >>> b = Draws(0); _ = b.uniform("channel.drop", (3,))
        >>> torch.equal(a, b.uniform("plant.xi", (3,)))  # other streams do not move it
        True
    """

    def __init__(self, seed: int = 0, *, dtype: torch.dtype = torch.float32, device="cpu"):
        self.dtype = dtype
        self.device = torch.device(device)
        self.root_seed = int(seed)
        self.streams: dict[str, torch.Generator] = {}
        self._by_name: dict[str, torch.Generator] = {}  # draw name -> its stream's generator

    def seed(self, seed: int) -> None:
        """Start every stream again from ``seed``."""
        self.root_seed = int(seed)
        self.streams.clear()
        self._by_name.clear()

    def stream(self, stream: str) -> torch.Generator:
        """The generator of ``stream`` (made and seeded on first use)."""
        g = self.streams.get(stream)
        if g is None:
            g = torch.Generator(device=self.device)
            g.manual_seed(stream_seed(self.root_seed, stream))
            self.streams[stream] = g
        return g

    def _gen(self, name: str) -> torch.Generator:
        g = self._by_name.get(name)
        if g is None:
            g = self._by_name[name] = self.stream(stream_of(name))
        return g

    def get_state(self) -> dict[str, torch.Tensor]:
        """``{stream: generator state}`` (uint8 tensors): part of the environment's state."""
        return {name: g.get_state() for name, g in sorted(self.streams.items())}

    def set_state(self, state: dict[str, torch.Tensor]) -> None:
        """Restore :meth:`get_state`'s streams; the others start from their seeds again."""
        if not isinstance(state, dict):
            raise ValueError(
                "draws state: a dict {stream: generator state} (a checkpoint of this version)"
            )
        self.streams.clear()
        self._by_name.clear()
        for name, st in state.items():
            self.stream(name).set_state(st.clone())

    def uniform(self, name: str, shape: tuple[int, ...]) -> torch.Tensor:
        """U[0, 1) samples from the stream of ``name``."""
        return torch.rand(shape, generator=self._gen(name), dtype=self.dtype, device=self.device)

    def normal(self, name: str, shape: tuple[int, ...]) -> torch.Tensor:
        """Standard normal samples from the stream of ``name``."""
        return torch.randn(shape, generator=self._gen(name), dtype=self.dtype, device=self.device)

    def integers(self, name: str, high: int, shape: tuple[int, ...]) -> torch.Tensor:
        """Integers uniform in ``0 .. high - 1`` (int64) from the stream of ``name``."""
        return torch.randint(
            0, high, shape, generator=self._gen(name), dtype=torch.int64, device=self.device
        )


class GroupedDraws:
    """The :class:`Draws` of several seeds side by side: one batch of ``len(seeds) * per`` episodes.

    The batch is laid out by group: group ``k`` is rows ``k * per .. (k + 1) * per - 1`` and
    draws from its own streams seeded ``seeds[k]``, so every call gives group ``k`` exactly
    the numbers ``Draws(seeds[k])`` gives a ``per``-episode environment for the same call
    sequence (each call asks every group for shape ``(per, ...)``, in group order). Every
    call must ask for the whole batch, batch first (``shape[0] == len(seeds) * per``), as
    every component does; any other shape is refused.

    Args:
        seeds: the seed of each group (the seed of that group's single-seed environment).
        per: episodes per group.
        dtype: floating dtype of the draws.
        device: device of the generators and draws.

    Examples:
        >>> d = GroupedDraws([0, 1], 3)
        >>> torch.equal(d.uniform("channel.drop", (6,))[3:], Draws(1).uniform("channel.x", (3,)))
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

    def get_state(self) -> list[dict[str, torch.Tensor]]:
        """The groups' :meth:`Draws.get_state`, in group order."""
        return [g.get_state() for g in self.groups]

    def set_state(self, state: list[dict[str, torch.Tensor]]) -> None:
        if not isinstance(state, (list, tuple)) or len(state) != self.num_groups:
            raise ValueError(
                f"draws state: a grouped env needs a list of {self.num_groups} stream states "
                "(one per group)"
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
        """U[0, 1) samples, each group's rows from its own streams."""
        sub = self._per_group(name, shape)
        return torch.cat([g.uniform(name, sub) for g in self.groups])

    def normal(self, name: str, shape: tuple[int, ...]) -> torch.Tensor:
        """Standard normal samples, each group's rows from its own streams."""
        sub = self._per_group(name, shape)
        return torch.cat([g.normal(name, sub) for g in self.groups])

    def integers(self, name: str, high: int, shape: tuple[int, ...]) -> torch.Tensor:
        """Integers uniform in ``0 .. high - 1`` (int64), each group's rows from its own streams."""
        sub = self._per_group(name, shape)
        return torch.cat([g.integers(name, high, sub) for g in self.groups])
