"""``algo=none``: no training; the controller runs as configured (a zero action)."""

from __future__ import annotations

from dataclasses import dataclass

from cps_bench.config.base import AlgoConfig
from cps_bench.config.registry import ALGOS


@dataclass
class NoAlgoConfig(AlgoConfig):
    name: str = "none"


ALGOS.register("none", schema=NoAlgoConfig, impl=None, order=0, trains=False)
