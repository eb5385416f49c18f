from __future__ import annotations

import copy
import json
import os
from pathlib import Path

import hydra
import pytest
import torch

torch.set_num_threads(1)


def _compose_cache():
    """Hydra's ``compose``, memoised for the tests' process: a composition takes about 0.4 s
    and the suite composes the same overrides many times.

    The key holds everything the composition reads: the overrides and config name, the
    working directory (``hydra.runtime.cwd``), every config source on the search path (the
    primary one and ``hydra.searchpath=[file://...]`` in the overrides), the modification
    time and size of each yaml file under those folders, and the ConfigStore's registered
    nodes (a schema registered or taken out by a test changes the key). A hit returns a deep
    copy, so a test that edits its config changes nobody else's. Errors are not cached.
    """
    from hydra.core.config_store import ConfigStore
    from hydra.core.global_hydra import GlobalHydra

    original = hydra.compose
    cache: dict = {}

    def store_key(node, prefix=""):
        out = []
        for name, child in sorted(node.items()):
            if isinstance(child, dict):
                out.extend(store_key(child, f"{prefix}{name}/"))
            else:
                out.append((prefix + name, id(child), id(child.node)))
        return out

    def folders(overrides) -> list[str]:
        paths = [
            e.path
            for e in GlobalHydra.instance().config_loader().get_search_path().get_path()
            if e.provider != "hydra" and e.path and not e.path.startswith("pkg://")
        ]
        for ov in overrides:
            if ov.startswith("hydra.searchpath="):
                paths += [p.strip(" []") for p in ov.split("=", 1)[1].split(",")]
        return [p.removeprefix("file://") for p in paths]

    def files_key(dirs):
        out = []
        for d in dirs:
            for root, _, names in os.walk(d):
                for n in sorted(names):
                    if n.endswith((".yaml", ".yml")):
                        st = os.stat(os.path.join(root, n))
                        out.append((root, n, st.st_mtime_ns, st.st_size))
        return tuple(out)

    def compose(config_name=None, overrides=None, return_hydra_config=False, **kwargs):
        ovs = tuple(overrides or ())
        key = (
            config_name, ovs, return_hydra_config, tuple(sorted(kwargs.items())), os.getcwd(),
            files_key(folders(ovs)), tuple(store_key(ConfigStore.instance().repo)),
        )  # fmt: skip
        if key not in cache:
            cache[key] = original(
                config_name=config_name,
                overrides=list(ovs),
                return_hydra_config=return_hydra_config,
                **kwargs,
            )
        return copy.deepcopy(cache[key])

    return compose


hydra.compose = _compose_cache()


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
