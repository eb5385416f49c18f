"""``hydra/sweeper=grids``: a sweep that is the union of Cartesian grids.

Hydra's basic sweeper runs one Cartesian product. A study such as the paper's is two:
trained controllers (controller × algo × reward × seed) and baselines (controller ×
seed, the reward being irrelevant to them). Here ``hydra.sweeper.grids`` lists grids,
each a mapping ``key: "v1,v2"`` like ``hydra.sweeper.params``; the command line's
overrides (sweeps included) are crossed with every grid, a grid's own keys taking
precedence. Without ``grids`` it behaves as the basic sweeper.

A grid value may name the registry's options instead of listing them:
``reward: ${cps_bench.choices:reward}`` is every registered reward,
``controller: ${cps_bench.choices:controller,tunable}`` every controller with learnable
parameters, ``algo: ${cps_bench.choices:algo,trains}`` every training algorithm
(:func:`cps_bench.config.registry.choices`). Loading this plugin registers that resolver, so
Hydra resolves the values when it instantiates the sweeper whatever the task function;
:func:`expand_grids` resolves what is still unresolved (plain dicts, nodes composed
elsewhere) before it expands a grid, so a component registered at run time joins the sweep.

``hydra.sweeper.reverse: true`` launches the jobs in the reverse of the listed order. A
pool of workers that takes jobs in order ends on the last-listed ones; listing the cheap
jobs first and reversing starts the longest ones first, so the pool does not finish on one
long job running alone.
"""

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
from hydra.core.config_store import ConfigStore
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import OmegaConf
from omegaconf.errors import InterpolationResolutionError

from cps_bench.config import registry  # noqa: F401  (registers the cps_bench.choices resolver)
from cps_bench.config.base import ConfigError


@dataclass
class GridsSweeperConf:
    _target_: str = "hydra_plugins.cps_bench_sweeper.grids.GridsSweeper"
    # no PEP 604 unions here: Hydra loads plugin modules outside sys.modules, and
    # OmegaConf needs typing.Optional
    max_batch_size: int | None = None
    params: dict[str, str] | None = None
    grids: list[Any] = field(default_factory=list)
    reverse: bool = False  # launch the jobs last-listed first


ConfigStore.instance().store(
    group="hydra/sweeper", name="grids", node=GridsSweeperConf, provider="cps_bench"
)


def resolve_grid(grid: Mapping) -> dict[str, Any]:
    """``grid`` with its interpolations resolved (``${cps_bench.choices:reward}`` -> the
    registered rewards, ``"exp,pro,lya,lin"``); a plain dict or an OmegaConf node.

    Raises:
        ConfigError: a value names no registered option (the message names the grid key).
    """
    node = grid if OmegaConf.is_config(grid) else OmegaConf.create(dict(grid))
    out = {}
    for key in node:
        try:
            out[key] = node[key]
        except InterpolationResolutionError as exc:
            cause = _chained(exc, ConfigError)
            if cause is None:
                raise
            raw = OmegaConf.to_container(node)[key]
            raise ConfigError(str(key), raw, cause.allowed) from None
    return out


def _chained(exc: BaseException | None, kind: type) -> Any:
    """The first exception of type ``kind`` in ``exc``'s chain (OmegaConf wraps a resolver's)."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, kind):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return None


def expand_grids(
    arguments: list[str],
    grids: list[Mapping] | None,
    params: dict | None = None,
    config_loader=None,
) -> list[list[str]]:
    """Every job's overrides: ``arguments`` (+ ``params``) crossed with each grid.

    ``grids`` are mappings ``key: "v1,v2"`` (plain dicts or OmegaConf nodes); their
    interpolations are resolved first (:func:`resolve_grid`).
    """
    parser = OverridesParser.create(config_loader=config_loader)
    base = [f"{k}={v}" for k, v in (params or {}).items()]
    jobs: list[list[str]] = []
    for grid in grids or [{}]:
        grid_lines = [f"{k}={v}" for k, v in resolve_grid(grid).items()]
        grid_keys = {parser.parse_override(g).get_key_element() for g in grid_lines}
        rest = [
            a
            for a in [*base, *arguments]
            if parser.parse_override(a).get_key_element() not in grid_keys
        ]
        parsed = parser.parse_overrides([*rest, *grid_lines])
        jobs.extend(BasicSweeper.split_arguments(parsed, None)[0])
    return jobs


class GridsSweeper(BasicSweeper):
    """The basic sweeper over the union of ``grids`` (see the module docstring)."""

    def __init__(
        self,
        max_batch_size: int | None = None,
        params: dict | None = None,
        grids: list | None = None,
        reverse: bool = False,
    ):
        super().__init__(max_batch_size=max_batch_size, params=params)
        self.grids = list(grids or [])  # resolved when expanded (a registry may have grown)
        self.reverse = reverse

    def validate_batch_is_legal(self, batch) -> None:
        """Hydra composes every job of a batch before launching it; the jobs that
        ``python -m cps_bench.run`` composed and checked already in this process
        (:data:`cps_bench.config.schema.PRECHECKED`) are not composed again (0.23 s a job: 5 s of
        the paper study's start-up). The set is read from :mod:`cps_bench.config.schema`, not from
        this module: Hydra runs its plugin modules outside ``sys.modules``, so the sweeper
        Hydra launches is not this module's copy."""
        from cps_bench.config.schema import PRECHECKED

        rest = [job for job in batch if tuple(job) not in PRECHECKED]
        self.validated = len(rest)  # what this batch composed (tests)
        if rest:
            super().validate_batch_is_legal(rest)

    def split_arguments(self, overrides, max_batch_size):  # type: ignore[override]
        if not self.grids and not self.reverse:
            return BasicSweeper.split_arguments(overrides, max_batch_size)
        lines = [o.input_line for o in overrides]
        jobs = expand_grids(lines, self.grids)
        if self.reverse:
            jobs.reverse()
        if max_batch_size is None:
            return [jobs]
        return [jobs[i : i + max_batch_size] for i in range(0, len(jobs), max_batch_size)]
