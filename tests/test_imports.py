"""The import graph of cps_bench has no cycle, even with every function-level import.

The graph is read from the sources (``ast``): an edge for every ``import`` of a cps_bench
module, at module level or inside a function (so no function-level import is needed to
break a cycle), plus the package ``__init__`` modules an import runs, plus the registry's
discovery: :mod:`cps_bench.config` imports every module of the registered packages when
it is imported. ``TYPE_CHECKING`` blocks are left out (they never run). The entry-point
modules of the command line (run, sweep, cli, tracking, sync, ui, jobs, progress) are
outside the layers checked here.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import cps_bench
from cps_bench.registry import REGISTRIES

ROOT = Path(cps_bench.__file__).parent
ENTRY_POINTS = {"run", "sweep", "cli", "tracking", "sync", "ui", "jobs", "progress"}


def _modules() -> dict[str, Path]:
    out = {}
    for path in ROOT.rglob("*.py"):
        rel = path.relative_to(ROOT.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _parents(name: str) -> list[str]:
    parts = name.split(".")
    return [".".join(parts[:i]) for i in range(2, len(parts))]


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING"
    )


def _imports(name: str, path: Path) -> set[str]:
    found: set[str] = set()
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]

    def visit(node: ast.AST) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _is_type_checking(child):
                continue
            if isinstance(child, ast.Import):
                found.update(a.name for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:
                    base = ".".join(package.split(".")[: len(package.split(".")) - child.level + 1])
                    base = f"{base}.{child.module}" if child.module else base
                found.add(base)
                found.update(f"{base}.{a.name}" for a in child.names)
            visit(child)

    visit(ast.parse(path.read_text()))
    mods = {m for m in found if m in MODULES and m != name}
    return {p for m in mods for p in (*_parents(m), m) if p in MODULES and p != name}


def _graph() -> dict[str, set[str]]:
    graph = {name: _imports(name, path) for name, path in MODULES.items()}
    for reg in REGISTRIES.values():  # config.py discovers the registered packages
        graph["cps_bench.config"] |= {m for m in MODULES if m.startswith(reg.package + ".")}
    skip = {f"cps_bench.{e}" for e in ENTRY_POINTS}
    return {k: {v for v in vs if v not in skip} for k, vs in graph.items() if k not in skip}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def dfs(u: str) -> list[str] | None:
        state[u] = 1
        stack.append(u)
        for v in sorted(graph.get(u, ())):
            if state.get(v) == 1:
                return stack[stack.index(v) :] + [v]
            if v not in state and (found := dfs(v)):
                return found
        stack.pop()
        state[u] = 2
        return None

    for u in sorted(graph):
        if u not in state and (found := dfs(u)):
            return found
    return None


def test_import_graph_has_no_cycle():
    graph = _graph()
    assert len(graph) > 40  # the walk found the package
    assert "cps_bench.envs.attacks.drift" in graph["cps_bench.config"]
    assert _cycle(graph) is None, " -> ".join(_cycle(graph))


def test_the_cycle_check_finds_a_cycle():
    graph = _graph()
    graph["cps_bench.schemas"] = {"cps_bench.assembly"}  # assembly -> config -> schemas
    cycle = _cycle(graph)
    assert cycle is not None and cycle[0] == cycle[-1]


@pytest.mark.slow  # three fresh interpreters importing torch
@pytest.mark.parametrize(
    "module",
    ["cps_bench.envs.attacks.drift", "cps_bench.agents.ppo", "cps_bench.report_plots"],
)
def test_a_component_imports_first_in_a_fresh_interpreter(module):
    out = subprocess.run(
        [
            sys.executable,
            "-c",
            f"import {module}; import cps_bench.config as c; print(len(c.ATTACKS.names()))",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert int(out.stdout.strip()) >= 6
