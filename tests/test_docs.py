"""The documentation: the site builds with warnings as errors, every relative link of
README.md and docs/ points at a file and an anchor that exist, the API reference covers
every module, and every code block is either run here or marked as not run.

The convention (docs/testing.md, "The documentation"): the line before a fenced code block
is one of

* ``<!-- run -->``: this file runs the block (commands, a transcript, or python);
* ``<!-- run by tests/<file>.py -->``: that test file runs it (it reads the page);
* ``<!-- not run: <why> -->``: the block is not run (a training, a sweep, an outline).
"""

from __future__ import annotations

import io
import os
import re
import shlex
import subprocess
import sys
import types
from contextlib import redirect_stderr, redirect_stdout
from dataclasses import dataclass
from pathlib import Path

import pytest
from markdown.extensions.toc import slugify

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = [ROOT / "README.md", *sorted(DOCS.rglob("*.md"))]
MARKER = re.compile(r"^<!--\s*(not run|run by (\S+)|run)(?::\s*(.*?))?\s*-->$")
FENCE = re.compile(r"^(\s*)(```+|~~~+)\s*([\w+-]*)")
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
MODULE_COMMANDS = {
    "cps_bench.run": "run",
    "cps_bench.runner.reevaluate": "evaluate",
    "cps_bench.report": "report",
    "cps_bench.runner.sync": "sync",
    "cps_bench.runner.ui": "ui",
}


def rel(path: Path) -> str:
    return path.relative_to(ROOT).as_posix() if path.is_relative_to(ROOT) else path.name


@dataclass
class Block:
    page: Path
    line: int  # of the opening fence, 1-based
    lang: str
    body: str
    marker: tuple[str, str | None] | None  # ("run" | "not run" | "run by", test file)

    @property
    def where(self) -> str:
        return f"{rel(self.page)}:{self.line}"


def blocks_of(page: Path) -> list[Block]:
    """The fenced code blocks of a page, each with the marker on the line before it."""
    lines = page.read_text().splitlines()
    out, i = [], 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        indent, fence, lang = m.groups()
        j = i + 1
        while j < len(lines) and not lines[j].strip().startswith(fence[:3]):
            j += 1
        body = "\n".join(line[len(indent) :] for line in lines[i + 1 : j]) + "\n"
        k = i - 1
        while k >= 0 and not lines[k].strip():
            k -= 1
        mk = MARKER.match(lines[k].strip()) if k >= 0 else None
        marker = None
        if mk:
            kind = "run by" if mk.group(2) else mk.group(1)
            marker = (kind, mk.group(2))
        out.append(Block(page, i + 1, lang, body, marker))
        i = j + 1
    return out


ALL_BLOCKS = [b for p in PAGES for b in blocks_of(p)]


def outside_code(text: str) -> str:
    """The page without its fenced blocks and inline code spans (their links are not links)."""
    kept, fenced = [], False
    for line in text.splitlines():
        if FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            kept.append(re.sub(r"`[^`]*`", "", line))
    return "\n".join(kept)


def anchors_of(page: Path) -> set[str]:
    """The ids Python-Markdown's toc gives the page's headings (mkdocs' own anchors)."""
    seen: set[str] = set()
    fenced = False
    for line in page.read_text().splitlines():
        if FENCE.match(line):
            fenced = not fenced
            continue
        m = None if fenced else re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if not m:
            continue
        title = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", m.group(1))  # links: their text
        title = re.sub(r"[`*]", "", title)
        base = slug = slugify(title, "-")
        n = 0
        while slug in seen:
            n += 1
            slug = f"{base}_{n}"
        seen.add(slug)
    return seen


# ------------------------------------------------------------------------------ the site


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """``mkdocs build --strict`` into a temporary folder, started before the other tests
    of this file run (it overlaps with them) and awaited by the tests that read it."""
    out = tmp_path_factory.mktemp("site")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1", "DOCS_SEARCH": "false"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-d", str(out)],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    state: dict = {}

    def wait() -> tuple[Path, int, str]:
        if not state:
            log, _ = proc.communicate(timeout=600)
            state.update(rc=proc.returncode, log=log)
        return out, state["rc"], state["log"]

    yield wait
    if proc.poll() is None:
        proc.kill()
        proc.wait()


@pytest.fixture(scope="module", autouse=True)
def _start_the_build_first(site):
    """Every test of the file starts the build (module fixture: the first one does)."""


def test_the_site_builds_strictly_without_a_warning(site):
    out, rc, log = site()
    warnings = [line for line in log.splitlines() if "WARNING" in line or "ERROR" in line]
    assert rc == 0 and not warnings, "mkdocs build --strict:\n" + log
    # the API reference is rendered from the docstrings
    api = (out / "api" / "config" / "index.html").read_text()
    assert "cps_bench.config.registry.Registry" in api and "Add <code>name</code>" in api
    assert ":func:<code>" not in api and ":class:<code>" not in api  # roles shown as code
    # a study folder gets its index with its figures; README.md is a page
    study = (out / "paper_sweep" / "index.html").read_text()
    assert 'src="../dynamic_response.png"' in study or 'src="dynamic_response.png"' in study
    assert (out / "paper_sweep" / "paired.csv").is_file()
    readme = (out / "readme" / "index.html").read_text()
    assert "Headline result" in readme and 'src="../paper_sweep/forest.png"' in readme
    assert 'href="../readme/"' in (out / "usage" / "index.html").read_text()  # ../README.md


def test_the_readme_page_keeps_docs_links_and_shows_other_files_as_paths():
    sys.path.insert(0, str(ROOT))
    try:
        import mkdocs_hooks as hooks
    finally:
        sys.path.remove(str(ROOT))
    text = (
        "[usage](docs/usage.md#train) ![f](docs/paper_sweep/error_bars.png) [make](Makefile) "
        "[`Makefile`](Makefile) [web](https://example.org) [top](#top)\n"
        "```\n[not a link](docs/x.md)\n```\n"
    )
    assert hooks.readme_page(text, ROOT) == (
        "[usage](usage.md#train) ![f](paper_sweep/error_bars.png) make (`Makefile`) "
        "`Makefile` [web](https://example.org) [top](#top)\n"
        "```\n[not a link](docs/x.md)\n```\n"
    )


# ------------------------------------------------------------------------------ links


@pytest.mark.parametrize("page", PAGES, ids=rel)
def test_every_relative_link_points_at_a_file_and_anchor_that_exist(page):
    bad = []
    for target in LINK.findall(outside_code(page.read_text())):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, mailto:
            continue
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if not dest.exists():
            bad.append(f"{target}: no such file")
        elif anchor and dest.suffix == ".md" and anchor not in anchors_of(dest):
            bad.append(f"{target}: no heading #{anchor} in {rel(dest)}")
    assert not bad, f"{rel(page)}: " + "; ".join(bad)


def test_the_link_check_finds_a_broken_link_and_a_broken_anchor(tmp_path):
    page = tmp_path / "p.md"
    page.write_text("# Top\n\n## A `b` c\n\n[x](#a-b-c) [y](#nope) [z](missing.md)\n")
    assert anchors_of(page) == {"top", "a-b-c"}
    targets = LINK.findall(outside_code(page.read_text()))
    assert targets == ["#a-b-c", "#nope", "missing.md"]


# the records of past runs name the test files where they were then (mutation.md says where
# they are now); every other page, the sources and the tools' configuration name them as they are
RECORDED = ("docs/history.md", "docs/mutation.md", "docs/paper_", "docs/resilient", "docs/plant_")
TEST_FILE = re.compile(r"\btests/[\w/]+\.py\b")


def test_every_test_file_named_exists():
    """A test file that README.md, docs/, a source's docstring, setup.cfg (mutmut's test
    selection) or the Makefile names is there (docs/testing.md, "Where a test lives")."""
    sources = [p for p in PAGES if not rel(p).startswith(RECORDED)]
    for folder in ("cps_bench", "tests", "experiments", "benchmarks", "hydra_plugins"):
        sources += sorted((ROOT / folder).rglob("*.py"))
    sources += [ROOT / "setup.cfg", ROOT / "pyproject.toml", ROOT / "Makefile"]
    missing = [
        f"{rel(p)}: {name}"
        for p in sources
        for name in TEST_FILE.findall(p.read_text())
        if not (ROOT / name).is_file()
    ]
    assert not missing, f"test files that do not exist: {missing}"


def test_the_api_reference_covers_every_module():
    listed = set()
    for page in (DOCS / "api").glob("*.md"):
        listed |= set(re.findall(r"^::: (\S+)", page.read_text(), flags=re.M))
    modules = []
    for path in sorted((ROOT / "cps_bench").rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        if any(p.startswith("_") for p in parts[1:-1]) or parts[-1] == "__main__":
            continue
        modules.append(name)
    # a package page renders its submodules (show_submodules), so the package covers them
    missing = [m for m in modules if not any(m == n or m.startswith(n + ".") for n in listed)]
    missing = [m for m in missing if m != "cps_bench"]
    assert not missing, f"modules on no page of docs/api/: {missing}"


# ------------------------------------------------------------------------------ code blocks


def test_every_code_block_is_run_or_marked_not_run():
    unmarked = [b.where for b in ALL_BLOCKS if b.marker is None]
    assert not unmarked, (
        "code blocks without <!-- run -->, <!-- run by tests/<file>.py --> or "
        f"<!-- not run: <why> --> on the line before: {unmarked}"
    )
    for b in ALL_BLOCKS:
        if b.marker and b.marker[0] == "run by":
            test = ROOT / b.marker[1]
            assert test.is_file(), f"{b.where}: {b.marker[1]} does not exist"
            assert b.page.name in test.read_text(), f"{b.where}: {b.marker[1]} does not read it"


def test_the_block_parser_reads_markers_and_indented_fences(tmp_path):
    page = tmp_path / "p.md"
    page.write_text(
        "<!-- not run: slow -->\n```bash\nmake sweep\n```\n\n* item\n\n  <!-- run -->\n"
        "  ```bash\n  cps-bench --help\n  ```\n\n```\nno marker\n```\n"
    )
    got = [(b.line, b.lang, b.body, b.marker) for b in blocks_of(page)]
    assert got == [
        (2, "bash", "make sweep\n", ("not run", None)),
        (9, "bash", "cps-bench --help\n", ("run", None)),
        (13, "", "no marker\n", None),
    ]


def commands(body: str) -> list[tuple[str, list[str]]]:
    """``(command, expected output lines)`` of a block: a transcript (``$ cmd`` lines, each
    followed by what it prints) or plain commands (each expected to exit 0)."""
    joined = body.replace("\\\n", " ")
    lines = joined.splitlines()
    if not any(line.startswith("$ ") for line in lines):
        return [(line, []) for line in lines if line.strip() and not line.lstrip().startswith("#")]
    out: list[tuple[str, list[str]]] = []
    for line in lines:
        if line.startswith("$ "):
            out.append((line[2:], []))
        elif line.strip() and out:
            out[-1][1].append(line.strip())
    return out


def run_command(cmd: str, cwd: Path) -> tuple[int, str]:
    """Run one command line: ``cps-bench ...`` and ``python -m cps_bench.<module> ...`` in
    this process through the console entry point (the code the command runs, without an
    interpreter's and torch's start-up per line); anything else in bash."""
    argv = shlex.split(cmd, comments=True)
    if argv[:2] == ["python", "-m"] and argv[2] in MODULE_COMMANDS:
        argv = ["cps-bench", MODULE_COMMANDS[argv[2]], *argv[3:]]
    if argv and argv[0] == "cps-bench":
        from cps_bench.runner.console import main

        buf = io.StringIO()
        old = os.getcwd()
        os.chdir(cwd)
        try:
            with redirect_stdout(buf), redirect_stderr(buf):
                try:
                    rc = main(argv[1:])
                except SystemExit as exc:
                    rc = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        finally:
            os.chdir(old)
        return int(rc or 0), buf.getvalue()
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}"}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    proc = subprocess.run(
        ["bash", "-c", cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=300
    )
    return proc.returncode, proc.stdout + proc.stderr


@pytest.fixture
def registries():
    """Components a page's code registers are unregistered afterwards."""
    from cps_bench.config.registry import REGISTRIES, load_all
    from tests.registered import unregister

    load_all()
    before = {kind: set(reg.names()) for kind, reg in REGISTRIES.items()}
    yield
    for kind, reg in REGISTRIES.items():
        for name in set(reg.names()) - before[kind]:
            unregister(reg, name)
    assert {kind: set(reg.names()) for kind, reg in REGISTRIES.items()} == before


RUN_PAGES = sorted({b.page for b in ALL_BLOCKS if b.marker == ("run", None)})


@pytest.mark.parametrize("page", RUN_PAGES, ids=rel)
def test_the_code_blocks_marked_run_work(page, tmp_path, registries):
    """The page's ``<!-- run -->`` blocks in order; its python blocks share one namespace
    (like a notebook's cells), in a temporary working directory."""
    module = types.ModuleType(f"docs_page_{page.stem}")  # a module: dataclasses look it up
    sys.modules[module.__name__] = module
    try:
        for block in (b for b in blocks_of(page) if b.marker == ("run", None)):
            run_block(block, module, tmp_path)
    finally:
        del sys.modules[module.__name__]


def run_block(block: Block, module: types.ModuleType, cwd: Path) -> None:
    """One block: python in the page's module, commands one by one."""
    if block.lang == "python":
        old = os.getcwd()
        os.chdir(cwd)
        try:
            exec(compile(block.body, block.where, "exec"), module.__dict__)
        finally:
            os.chdir(old)
    elif block.lang in ("bash", "sh", "console", ""):
        for cmd, expected in commands(block.body):
            rc, out = run_command(cmd, cwd)
            if expected:
                missing = [line for line in expected if line not in out]
                assert not missing, f"{block.where}: `{cmd}` did not print {missing}:\n{out}"
            else:
                assert rc == 0, f"{block.where}: `{cmd}` exited {rc}:\n{out}"
    else:
        pytest.fail(f"{block.where}: no runner for a ```{block.lang} block marked run")


def test_commands_read_transcripts_plain_lines_and_continuations():
    assert commands("$ cps-bench trian\nerror: unknown command\n\n$ cps-bench --help\n") == [
        ("cps-bench trian", ["error: unknown command"]),
        ("cps-bench --help", []),
    ]
    assert commands("# a comment\ncps-bench run \\\n    --help   # usage\n\nls\n") == [
        ("cps-bench run      --help   # usage", []),
        ("ls", []),
    ]


def test_a_block_marked_run_fails_on_other_output_or_a_failing_command(tmp_path):
    page = tmp_path / "p.md"
    module = types.ModuleType("docs_page_p")

    def block(lang: str, body: str) -> Block:
        return Block(page, 1, lang, body, ("run", None))

    run_block(block("", "$ cps-bench trian\nerror: unknown command 'trian'\n"), module, tmp_path)
    with pytest.raises(AssertionError, match="did not print"):
        run_block(block("", "$ cps-bench trian\nerror: something else\n"), module, tmp_path)
    with pytest.raises(AssertionError, match="exited 2"):
        run_block(block("bash", "cps-bench trian\n"), module, tmp_path)
    with pytest.raises(AssertionError, match="exited 3"):
        run_block(block("bash", "exit 3\n"), module, tmp_path)
    run_block(block("python", "x = 2\n"), module, tmp_path)
    run_block(
        block("python", "assert x == 2  # the page's cells share one module\n"), module, tmp_path
    )
    with pytest.raises(pytest.fail.Exception, match="no runner"):
        run_block(block("yaml", "a: 1\n"), module, tmp_path)
