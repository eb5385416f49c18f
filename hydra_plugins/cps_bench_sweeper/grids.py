"""``hydra/sweeper=grids``: a sweep that is the union of Cartesian grids.

Hydra's basic sweeper runs one Cartesian product. A study such as the paper's is two:
trained controllers (controller × algo × reward × seed) and baselines (controller ×
seed, the reward being irrelevant to them). Here ``hydra.sweeper.grids`` lists grids,
each a mapping ``key: "v1,v2"`` like ``hydra.sweeper.params``; the command line's
overrides (sweeps included) are crossed with every grid, a grid's own keys taking
precedence. Without ``grids`` it behaves as the basic sweeper.
"""

from dataclasses import dataclass, field
from typing import Any

from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
from hydra.core.config_store import ConfigStore
from hydra.core.override_parser.overrides_parser import OverridesParser


@dataclass
class GridsSweeperConf:
    _target_: str = "hydra_plugins.cps_bench_sweeper.grids.GridsSweeper"
    # no PEP 604 unions here: Hydra loads plugin modules outside sys.modules, and
    # OmegaConf needs typing.Optional
    max_batch_size: int | None = None
    params: dict[str, str] | None = None
    grids: list[Any] = field(default_factory=list)


ConfigStore.instance().store(
    group="hydra/sweeper", name="grids", node=GridsSweeperConf, provider="cps_bench"
)


def expand_grids(
    arguments: list[str],
    grids: list[dict] | None,
    params: dict | None = None,
    config_loader=None,
) -> list[list[str]]:
    """Every job's overrides: ``arguments`` (+ ``params``) crossed with each grid."""
    parser = OverridesParser.create(config_loader=config_loader)
    base = [f"{k}={v}" for k, v in (params or {}).items()]
    jobs: list[list[str]] = []
    for grid in grids or [{}]:
        grid_lines = [f"{k}={v}" for k, v in dict(grid).items()]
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
    ):
        super().__init__(max_batch_size=max_batch_size, params=params)
        self.grids = [dict(g) for g in (grids or [])]

    def split_arguments(self, overrides, max_batch_size):  # type: ignore[override]
        if not self.grids:
            return BasicSweeper.split_arguments(overrides, max_batch_size)
        lines = [o.input_line for o in overrides]
        jobs = expand_grids(lines, self.grids)
        if max_batch_size is None:
            return [jobs]
        return [jobs[i : i + max_batch_size] for i in range(0, len(jobs), max_batch_size)]
