"""Checks of the command line before Hydra starts: bad input gives one line, no traceback.

Hydra reports composition errors over several lines (and range errors would surface
inside a job). :func:`precheck` composes every job the command line describes —
single run or multirun sweep, including an experiment's ``hydra.sweeper.params`` —
and validates it, so a bad value stops the whole command before any work.
"""

from __future__ import annotations

import re
from pathlib import Path

from cps_bench.config import CONF_DIR, ConfigError, compose, to_object

_VALUE_FLAGS = {
    "--config-name",
    "-cn",
    "--config-path",
    "-cp",
    "--config-dir",
    "-cd",
    "--experimental-rerun",
}
_INFO_FLAGS = {
    "--help",
    "-h",
    "--hydra-help",
    "--cfg",
    "-c",
    "--info",
    "-i",
    "--version",
    "--shell-completion",
    "-sc",
    "--resolve",
    "-p",
    "--package",
}


def _options(group: str) -> list[str]:
    return sorted(p.stem for p in (Path(CONF_DIR) / group).glob("*.yaml"))


def _one_line(exc: BaseException) -> str:
    """A one-line description of a composition error that names the key."""
    msg = str(exc)
    m = re.search(r"Could not find '([^']+)/([^']+)'", msg)
    if m:
        group, value = m.groups()
        return f"{group}={value} is not an option: one of {', '.join(_options(group))}"
    m = re.search(r"Could not override '([^']+)'", msg)
    if m:
        key = m.group(1)
        parent = key.rsplit(".", 1)[0] if "." in key else ""
        try:
            node = compose([])
            for part in parent.split(".") if parent else []:
                node = node[part]
            allowed = ", ".join(sorted(str(k) for k in node))
        except Exception:
            allowed = "see conf/"
        return f"{key} is not a configuration key: keys of {parent or 'the config'} are {allowed}"
    m = re.search(r"Error merging override (\S+)", msg)
    if m:
        cause = str(exc.__cause__ or "").splitlines()
        return f"{m.group(1)} is not allowed: {cause[0] if cause else msg}"
    first = msg.strip().splitlines()[0] if msg.strip() else type(exc).__name__
    return first


def split_args(argv: list[str]) -> tuple[list[str], bool, bool]:
    """``(overrides, multirun, info_only)`` from Hydra's command line."""
    overrides, multirun, info = [], False, False
    skip = False
    for a in argv:
        if skip:
            skip = False
            continue
        if a in ("-m", "--multirun"):
            multirun = True
        elif a in _VALUE_FLAGS:
            skip = True
        elif a.split("=", 1)[0] in _INFO_FLAGS or a in _INFO_FLAGS:
            info = True
        elif a.startswith("-"):
            continue
        elif not (a.startswith("hydra.") or a.startswith("hydra/") or a.startswith("+hydra")):
            overrides.append(a)
    return overrides, multirun, info


def expand(overrides: list[str], multirun: bool) -> list[list[str]]:
    """Every job's overrides (a single one unless ``multirun``).

    A multirun crosses the command line with the sweeper's ``params`` and, for
    ``hydra/sweeper=grids`` (named experiments), with each of its ``grids``.
    """
    if not multirun:
        return [overrides]
    from hydra.core.override_parser.overrides_parser import OverridesParser

    from hydra_plugins.cps_bench_sweeper.grids import expand_grids

    parser = OverridesParser.create()
    parsed = parser.parse_overrides(overrides)
    first = [
        f"{o.get_key_element()}={next(iter(o.sweep_string_iterator()))}"
        if o.is_sweep_override()
        else o.input_line
        for o in parsed
    ]
    sweeper = compose(first, return_hydra=True).hydra.sweeper
    params = dict(sweeper.get("params") or {})
    grids = [dict(g) for g in (sweeper.get("grids") or [])]
    return expand_grids(overrides, grids or None, params)


def precheck(argv: list[str]) -> str | None:
    """The one-line error for the first bad job of the command line, or None."""
    overrides, multirun, info = split_args(argv)
    if info:
        return None
    try:
        jobs = expand(overrides, multirun)
        for job in jobs:
            to_object(compose(job))
    except ConfigError as exc:
        return str(exc)
    except Exception as exc:  # Hydra's composition and override-parser errors
        return _one_line(exc)
    return None
