"""The import graph of cps_bench has no cycle and points one way, from the runner down to
the configuration.

The graph is read from the sources (``ast``): an edge for every ``import`` of a cps_bench
module, at module level or inside a function (so no function-level import is needed to
break a cycle), plus the package ``__init__`` modules an import runs, plus, for the cycle
check. The registries' discovery imports the registered packages' modules when a registry
is first asked for its names, not when :mod:`cps_bench.config.schema` is imported, so it
adds no import-time edge. ``TYPE_CHECKING`` blocks are left out (they never
run), and so are ``if __name__ == "__main__":`` blocks (they run only in the program's own
``__main__`` module, never in the module others import).

The layers, lowest first (:data:`LAYERS`): files, processes and records (job states, the
tracking store) → configuration → envs → controllers → agents → evaluation → report →
runner. A module may import its own layer and those below it; the discovery of registered
components is by name, not an import, and is left out of the layer check.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import cps_bench

ROOT = Path(cps_bench.__file__).parent

# layer name -> the top-level modules and packages of cps_bench in it, lowest layer first
# ("": the package's own __init__)
LAYERS = {
    "records": {"", "records"},
    "config": {"config"},
    "envs": {"envs"},
    "controllers": {"controllers"},
    "agents": {"agents"},
    "evaluation": {"evaluation"},
    "report": {"report"},
    "runner": {"runner", "run"},
}
# modules whose layer is not their folder's
PLACED = {"cps_bench.envs.gym": "evaluation"}  # the gymnasium adapter: make_env, zero_policy
# the imports against the layers that remain, each with its reason; when one goes away the
# test fails until it is struck here
KNOWN_BREAKS = {
    # Config._check_oracle asks the registered plant class for a true model
    ("cps_bench.config.schema", "cps_bench.controllers"),
    ("cps_bench.config.schema", "cps_bench.controllers.oracle"),
}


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


def _is_main(node: ast.If) -> bool:
    t = node.test
    return isinstance(t, ast.Compare) and isinstance(t.left, ast.Name) and t.left.id == "__name__"


def _imports(name: str, path: Path) -> set[str]:
    found: set[str] = set()
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]

    def visit(node: ast.AST) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and (_is_type_checking(child) or _is_main(child)):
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


def _static_graph() -> dict[str, set[str]]:
    return {name: _imports(name, path) for name, path in MODULES.items()}


def _graph() -> dict[str, set[str]]:
    return _static_graph()


def layer_of(module: str) -> int:
    """The index in :data:`LAYERS` of ``module`` (``cps_bench.report.stats`` -> report)."""
    if module in PLACED:
        return list(LAYERS).index(PLACED[module])
    top = module.removeprefix("cps_bench").lstrip(".").split(".")[0]
    for i, members in enumerate(LAYERS.values()):
        if top in members or any(m.endswith("*") and top.startswith(m[:-1]) for m in members):
            return i
    raise KeyError(f"{module} is in no layer of LAYERS: add it to the layer of its role")


def layer_breaks(graph: dict[str, set[str]]) -> set[tuple[str, str]]:
    """The edges ``(importer, imported)`` from a lower layer to a higher one."""
    return {(a, b) for a, bs in graph.items() for b in bs if layer_of(b) > layer_of(a)}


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
    assert _cycle(graph) is None, " -> ".join(_cycle(graph))


def test_the_config_discovers_the_components_when_asked_not_when_imported():
    """Importing the configuration imports no component (so a component, the env assembly
    or the training entry can import the configuration without a cycle); the registries
    import their packages' modules the first time they are asked for their names."""
    code = (
        "import sys, cps_bench.config.schema as c\n"
        "print(sorted(m for m in sys.modules if m.startswith(('cps_bench.envs', "
        "'cps_bench.controllers', 'cps_bench.agents'))))\n"
        "print(len(c.ATTACKS.names()), 'cps_bench.envs.attacks.drift' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    before, after = out.stdout.splitlines()
    assert before == "[]"
    assert after.split()[1] == "True" and int(after.split()[0]) >= 6


def test_every_module_has_a_layer():
    for name in MODULES:
        layer_of(name)  # raises for a module no layer names


def test_the_imports_point_down_the_layers():
    breaks = layer_breaks(_static_graph())
    new = sorted(breaks - KNOWN_BREAKS)
    assert not new, "a lower layer imports a higher one: " + ", ".join(
        f"{a} -> {b}" for a, b in new
    )
    assert breaks == KNOWN_BREAKS, (
        f"no longer imported, strike from KNOWN_BREAKS: {KNOWN_BREAKS - breaks}"
    )


def test_the_layer_check_finds_an_upward_import():
    graph = _static_graph()
    graph["cps_bench.envs.channel"] |= {"cps_bench.agents.ppo"}
    graph["cps_bench.evaluation.kpi"] |= {"cps_bench.report.stats"}
    graph["cps_bench.report.build"] |= {"cps_bench.evaluation.evaluate"}  # downward: allowed
    assert layer_breaks(graph) - KNOWN_BREAKS == {
        ("cps_bench.envs.channel", "cps_bench.agents.ppo"),
        ("cps_bench.evaluation.kpi", "cps_bench.report.stats"),
    }


def test_main_blocks_and_type_checking_imports_are_not_edges(tmp_path):
    src = tmp_path / "m.py"
    src.write_text(
        "from typing import TYPE_CHECKING\n"
        "import cps_bench.evaluation.kpi\n"
        "if TYPE_CHECKING:\n    import cps_bench.report.build\n"
        "def f():\n    from cps_bench.evaluation import evaluate\n"
        'if __name__ == "__main__":\n    from cps_bench.run import cli\n'
    )
    assert _imports("cps_bench.m", src) == {
        "cps_bench.evaluation",  # a package's __init__ runs on the import of its module
        "cps_bench.evaluation.kpi",
        "cps_bench.evaluation.evaluate",
    }


def test_the_cycle_check_finds_a_cycle():
    graph = _graph()
    # assembly -> config.schema -> config.base, and back
    graph["cps_bench.config.base"] = {"cps_bench.controllers.assembly"}
    cycle = _cycle(graph)
    assert cycle is not None and cycle[0] == cycle[-1]


@pytest.mark.slow  # three fresh interpreters importing torch
@pytest.mark.parametrize(
    "module",
    ["cps_bench.envs.attacks.drift", "cps_bench.agents.ppo", "cps_bench.report.plots"],
)
def test_a_component_imports_first_in_a_fresh_interpreter(module):
    out = subprocess.run(
        [
            sys.executable,
            "-c",
            f"import {module}; import cps_bench.config.schema as c; print(len(c.ATTACKS.names()))",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert int(out.stdout.strip()) >= 6
