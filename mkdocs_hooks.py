"""MkDocs hooks of the documentation site (``hooks:`` in mkdocs.yml).

The markdown under ``docs/`` is written to read on its own (in a clone, on a forge), so it
links study folders as folders (``paper_sweep/``) and the guide as ``../README.md``. The site
keeps those links valid without changing the pages:

* every folder under ``docs/`` without an ``index.md`` (a committed study: the report's
  ``kpis.md``, ``claims.md``, CSV tables and figures) gets a generated ``index.md`` that lists
  its pages and tables and shows its figures, and a link to the folder points at it;
* the docstrings' Sphinx roles (``:func:`train```, ``:class:`~a.B```), which the Google-style
  rendering leaves as text, are shown as the code they name (on the API pages);
* ``README.md`` becomes the page ``readme.md``, its links into ``docs/`` made relative to the
  site, its links to other files of the repository kept as their paths in code, and a
  link to ``../README.md`` points at that page.
"""

from __future__ import annotations

import posixpath
import re
from pathlib import Path

from mkdocs.structure.files import File, Files

README_PAGE = "readme.md"
LINK = re.compile(r"(!?\[[^\]]*\])\(([^)\s]+)\)")
FENCE = re.compile(r"^\s*(```|~~~)")
ROLE = re.compile(r":(?:py:)?(?:mod|func|class|meth|data|attr|exc|obj|const):(<code>)~?")


def _repo(config) -> Path:
    return Path(config["config_file_path"]).resolve().parent


def _outside_fences(markdown: str, rewrite) -> str:
    """``rewrite`` applied to the markdown's lines outside fenced code blocks."""
    out, fenced = [], False
    for line in markdown.splitlines(keepends=True):
        if FENCE.match(line):
            fenced = not fenced
            out.append(line)
        else:
            out.append(line if fenced else rewrite(line))
    return "".join(out)


def study_index(folder: Path, docs: Path) -> str:
    """The generated ``index.md`` of a folder under ``docs/``: its pages, tables, figures."""
    rel = folder.relative_to(docs).as_posix()
    files = sorted(p for p in folder.iterdir() if p.is_file())
    pages = [p.name for p in files if p.suffix == ".md"]
    figures = [p.name for p in files if p.suffix in (".png", ".svg", ".jpg")]
    tables = [p.name for p in files if p.name not in pages and p.name not in figures]
    lines = [
        f"# `{rel}/`",
        "",
        f"The files of the committed study `docs/{rel}/`, as its sweep's report wrote them;",
        "[results.md](" + posixpath.relpath("results.md", rel) + ") says what they show.",
        "",
    ]
    if pages:
        lines += ["## Pages", ""] + [f"* [{n}]({n})" for n in pages] + [""]
    if tables:
        lines += ["## Tables and data", ""] + [f"* [{n}]({n})" for n in tables] + [""]
    if figures:
        lines += ["## Figures", ""]
        for n in figures:
            lines += [f"### {Path(n).stem}", "", f"![{n}]({n})", ""]
    return "\n".join(lines)


def readme_page(text: str, repo: Path) -> str:
    """README.md as a page at the site's root: ``docs/`` links made site-relative."""

    def rewrite(line: str) -> str:
        def one(m: re.Match) -> str:
            label, target = m.group(1), m.group(2)
            if re.match(r"^[a-z][a-z0-9+.-]*:|^#", target):
                return m.group(0)
            path = target.split("#", 1)[0]
            if path.startswith("docs/"):
                return f"{label}({target[len('docs/') :]})"
            if (repo / path).exists():  # a file of the repository the site does not serve
                name = label.lstrip("!")[1:-1]
                return f"{name} (`{path}`)" if name.strip("`") != path else f"`{path}`"
            return m.group(0)  # left for the link validation to report

        return LINK.sub(one, line)

    return _outside_fences(text, rewrite)


def on_files(files: Files, config) -> Files:
    docs = Path(config["docs_dir"]).resolve()
    for folder in sorted(p for p in docs.rglob("*") if p.is_dir()):
        rel = folder.relative_to(docs).as_posix()
        if any(part.startswith((".", "_")) for part in Path(rel).parts):
            continue
        if files.get_file_from_path(f"{rel}/index.md") is None:
            files.append(
                File.generated(config, f"{rel}/index.md", content=study_index(folder, docs))
            )
    readme = _repo(config) / "README.md"
    files.append(
        File.generated(config, README_PAGE, content=readme_page(readme.read_text(), _repo(config)))
    )
    return files


def on_page_markdown(markdown: str, page, config, files: Files) -> str:
    """Folder links → the folder's ``index.md``; ``../README.md`` → the README page."""
    docs = Path(config["docs_dir"]).resolve()
    here = posixpath.dirname(page.file.src_uri)

    def rewrite(line: str) -> str:
        def one(m: re.Match) -> str:
            label, target = m.group(1), m.group(2)
            if re.match(r"^[a-z][a-z0-9+.-]*:|^#", target):
                return m.group(0)
            path, _, anchor = target.partition("#")
            resolved = posixpath.normpath(posixpath.join(here, path))
            if resolved == "../README.md":
                new = posixpath.relpath(README_PAGE, here or ".")
            elif path.endswith("/") and (docs / resolved).is_dir():
                new = posixpath.relpath(f"{resolved}/index.md", here or ".")
            else:
                return m.group(0)
            return f"{label}({new}{'#' + anchor if anchor else ''})"

        return LINK.sub(one, line)

    return _outside_fences(markdown, rewrite)


def on_page_content(html: str, page, config, files: Files) -> str:
    """``:role:<code>x</code>`` of a rendered docstring → ``<code>x</code>``."""
    return ROLE.sub(r"\1", html) if page.file.src_uri.startswith("api/") else html
