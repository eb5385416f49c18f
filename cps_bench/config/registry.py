"""Registries of the pluggable components: plants, attacks, disturbances, rewards, controllers,
algorithms.

Each component is one module that registers itself, in the spirit of gymnasium's
``register`` and Hydra's ConfigStore::

    from cps_bench.config.registry import ATTACKS

    ATTACKS.register("replay", schema=ReplayParams, impl=ReplayAttack, order=50)

A registry knows the package its built-in modules live in and imports every module of
it the first time it is asked for its names (``pkgutil`` discovery, so a new module is
found without being listed anywhere). Everything that needs the list of choices reads
it here: the config validation and its ConfigStore options, the default training mix
and evaluation suite, the experiment grids (through the ``cps_bench.choices``
resolver), the report's ordering and colours and the tests' parametrisations.
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

from omegaconf import OmegaConf

from cps_bench.config.base import ConfigError


@dataclass(frozen=True)
class Entry:
    """One registered component.

    Args:
        name: the option's name (``attack=<name>``, ``reward=<name>``, ...).
        schema: its config dataclass (checks in ``__post_init__``).
        impl: the implementation (a class or a function; what it is depends on the kind).
        order: position in every listing (ties keep the registration order).
        meta: kind-specific facts, e.g. a reward's ``color``, whether a controller is
            ``tunable`` (has learnable parameters), whether an attack ``corrupts``.
    """

    name: str
    schema: type | None
    impl: Any
    order: float
    meta: dict[str, Any] = field(default_factory=dict)

    def __getattr__(self, key: str) -> Any:
        try:
            return self.__dict__["meta"][key]
        except KeyError:
            raise AttributeError(key) from None


class Registry:
    """Name → :class:`Entry` for one kind of component.

    Args:
        kind: the config group (``attack``, ``reward``, ``controller``, ``algo``).
        package: the package whose modules register the built-ins.
    """

    def __init__(self, kind: str, package: str):
        self.kind = kind
        self.package = package
        self._entries: dict[str, Entry] = {}
        self._loaded = False
        self.version = 0  # bumped by every change, so dependants can rebuild

    def register(
        self,
        name: str,
        *,
        schema: type | None = None,
        impl: Any = None,
        order: float | None = None,
        **meta,
    ) -> Entry:
        """Add ``name``; registering the same name twice is an error."""
        if name in self._entries:
            raise ValueError(f"{self.kind} {name!r} is already registered")
        order = float(len(self._entries) * 10 + 1000) if order is None else float(order)
        entry = Entry(name, schema, impl, order, dict(meta))
        self._entries[name] = entry
        self.version += 1
        return entry

    def load(self) -> None:
        """Import every module of the built-in package once (they register themselves)."""
        if self._loaded:
            return
        self._loaded = True
        pkg = importlib.import_module(self.package)
        for info in pkgutil.iter_modules(pkg.__path__):
            if not info.name.startswith("_"):
                importlib.import_module(f"{self.package}.{info.name}")

    def _sorted(self) -> list[Entry]:
        self.load()
        keys = {n: i for i, n in enumerate(self._entries)}
        return sorted(self._entries.values(), key=lambda e: (e.order, keys[e.name]))

    def names(self, **where: Any) -> tuple[str, ...]:
        """Registered names in order; ``where`` keeps those whose meta matches (unset = False)."""
        return tuple(
            e.name
            for e in self._sorted()
            if all(e.meta.get(k, False) == v for k, v in where.items())
        )

    def entries(self) -> list[Entry]:
        return self._sorted()

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def __contains__(self, name: object) -> bool:
        self.load()
        return name in self._entries

    def __getitem__(self, name: str) -> Entry:
        self.load()
        try:
            return self._entries[name]
        except KeyError:
            raise KeyError(
                f"{self.kind} {name!r} is not registered; one of {self.names()}"
            ) from None

    def check(self, key: str, value: Any) -> None:
        """Raise the one-line :class:`ConfigError` unless ``value`` is a registered name."""
        if value not in self:
            raise ConfigError(key, value, "one of " + ", ".join(self.names()))

    def index(self, name: str) -> int:
        """Position of ``name`` in :meth:`names` (the attack id written to the tensordict)."""
        return self.names().index(name)


ATTACKS = Registry("attack", "cps_bench.envs.attacks")
REWARDS = Registry("reward", "cps_bench.envs.rewards")
CONTROLLERS = Registry("controller", "cps_bench.controllers")
ALGOS = Registry("algo", "cps_bench.agents")
PLANTS = Registry("plant", "cps_bench.envs.plants")
DISTURBANCES = Registry("disturbance", "cps_bench.envs.disturbances")

REGISTRIES: dict[str, Registry] = {
    r.kind: r for r in (ATTACKS, REWARDS, CONTROLLERS, ALGOS, PLANTS, DISTURBANCES)
}


def load_all() -> None:
    """Import every built-in component (idempotent)."""
    for reg in REGISTRIES.values():
        reg.load()


def choices(kind: str, *where: str) -> str:
    """``"a,b,c"``: the registered names of ``kind`` for a sweep grid.

    ``where`` are meta flags that must be true, e.g. ``choices("controller", "tunable")``
    (controllers with learnable parameters) or ``choices("algo", "trains")``. Registered as
    the OmegaConf resolver ``${cps_bench.choices:controller,tunable}``, which the ``grids``
    sweeper resolves before it expands a grid. An unknown kind, or flags no registered
    component has, are a :class:`ConfigError` (a grid would otherwise lose its axis).
    """
    expr = ",".join(("cps_bench.choices:" + kind, *where))
    if kind not in REGISTRIES:
        raise ConfigError(expr, kind, "the kind is one of " + ", ".join(REGISTRIES))
    reg = REGISTRIES[kind]
    names = reg.names(**{w: True for w in where})
    if not names:
        flags = sorted({k for e in reg.entries() for k, v in e.meta.items() if v is True})
        raise ConfigError(
            expr,
            ",".join(where),
            f"no registered {kind} has these flags; flags in use: {', '.join(flags) or 'none'}",
        )
    return ",".join(names)


def seed_label(seed: int, seeds=None) -> str:
    """The seed part of a job's directory name: ``s3`` for ``seed=3``, ``s0-4`` for a set.

    Examples:
        >>> seed_label(3), seed_label(0, [0, 1, 2, 3, 4]), seed_label(0, [1, 5])
        ('s3', 's0-4', 's1_5')
    """
    if seeds is None:
        return f"s{seed}"
    seeds = [int(s) for s in seeds]
    if len(seeds) > 1 and seeds == list(range(seeds[0], seeds[0] + len(seeds))):
        return f"s{seeds[0]}-{seeds[-1]}"
    return "s" + "_".join(str(s) for s in seeds)


if not OmegaConf.has_resolver("cps_bench.seed_label"):
    # hydra.run.dir / hydra.sweep.subdir: ..._s3 for one seed, ..._s0-4 for a seed set
    OmegaConf.register_new_resolver("cps_bench.seed_label", seed_label)

if not OmegaConf.has_resolver("cps_bench.choices"):
    # ${cps_bench.choices:reward} -> "exp,pro,lya,lin" (the experiment grids read the registry)
    OmegaConf.register_new_resolver("cps_bench.choices", choices)
