from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import torch

torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def pytest_collection_modifyitems(config, items):
    """Under ``make mutate``: run the cheapest test modules first, so a mutant dies fast.

    mutmut runs each mutant's tests with ``-x`` in the order given; this orders the test
    modules by their total duration in mutmut's stats run (``mutmut-stats.json``), keeping
    the order inside a module (module-scoped fixtures are built once). No effect otherwise.
    """
    name = os.environ.get("MUTANT_UNDER_TEST", "")
    stats = Path("mutmut-stats.json")
    if (
        not name
        or name in ("stats", "mutant_generation", "fail", "list_all_tests")
        or not stats.exists()
    ):
        return
    durations = json.loads(stats.read_text()).get("duration_by_test", {})
    per_module: dict[str, float] = {}
    for nodeid, seconds in durations.items():
        module = nodeid.split("::")[0].removeprefix("mutants/")
        per_module[module] = per_module.get(module, 0.0) + seconds
    rank = {item.nodeid.split("::")[0]: i for i, item in enumerate(items)}
    items.sort(
        key=lambda item: (
            per_module.get(item.nodeid.split("::")[0], float("inf")),
            rank[item.nodeid.split("::")[0]],
        )
    )
