"""Checks of the command line before Hydra starts: bad input gives one line, no traceback.

Hydra reports composition errors over several lines (and range errors would surface
inside a job). :func:`precheck` composes every job the command line describes —
single run or multirun sweep, including an experiment's ``hydra.sweeper.params`` —
and validates it, so a bad value stops the whole command before any work.
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from cps_bench.config import schema as config
from cps_bench.config.schema import CONF_DIR, Config, ConfigError, compose, to_object

RESUME_KEY = "sweep.resume"
SWEEP_FILE = "sweep.json"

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
    """The options of a config group: its files under ``conf/``; for ``hydra/<group>``
    (launcher, sweeper) the plugins' too."""
    files = sorted(p.stem for p in (Path(CONF_DIR) / group).glob("*.yaml"))
    if not group.startswith("hydra/"):
        return files
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    try:
        GlobalHydra.instance().clear()
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            loader = GlobalHydra.instance().config_loader()
            return sorted(set(loader.get_group_options(group)) | set(files))
    except Exception:
        return files


def _one_line(exc: BaseException, overrides: list[str] = ()) -> str:
    """A one-line description of a composition error that names the key.

    ``overrides``: the command line's; its group choices (``plant=tank``) select the node
    whose keys an unknown key's message lists.
    """
    msg = str(exc)
    m = re.search(r"Could not find '([^']+)/([^']+)'", msg)
    if m:
        group, value = m.groups()
        return f"{group}={value} is not an option: one of {', '.join(_options(group))}"
    m = re.search(r"Could not override '([^']+)'", msg)
    if m:
        key = m.group(1)
        parent = key.rsplit(".", 1)[0] if "." in key else ""
        groups = [
            o
            for o in overrides
            if "=" in o and "." not in o.split("=", 1)[0] and "," not in o and o[0] not in "+~"
        ]
        try:
            node = compose(groups)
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


def _hydra_groups(argv: list[str]) -> list[str]:
    """The ``hydra/<group>=<option>`` choices of the command line (launcher, sweeper)."""
    return [a for a in argv if a.startswith("hydra/") and "=" in a]


def _sweeper_args(argv: list[str]) -> list[str]:
    """The sweeper's overrides of the command line (``hydra/sweeper=``, ``hydra.sweeper.*``)."""
    return [
        a
        for a in argv
        if a.lstrip("+~").startswith(("hydra/sweeper=", "hydra.sweeper.")) and "=" in a
    ]


def _unknown_keys(node: DictConfig, schema: type, prefix: str = "") -> list[str]:
    """Keys of ``node`` that its dataclass ``schema`` does not declare (``+key=...`` typos)."""
    fields = {f.name: f for f in dataclasses.fields(schema)}
    bad = []
    for key in node:
        path = f"{prefix}{key}"
        if key not in fields:
            bad.append(path)
            continue
        sub = OmegaConf.get_type(node, key)
        if dataclasses.is_dataclass(sub) and isinstance(node[key], DictConfig):
            bad += _unknown_keys(node[key], sub, f"{path}.")
    return bad


def check_job(cfg: DictConfig) -> str | None:
    """The one-line error of one composed job, or None."""
    bad = _unknown_keys(cfg, Config)
    if bad:
        key = bad[0]
        allowed = ", ".join(sorted(f.name for f in dataclasses.fields(Config)))
        parent = key.rsplit(".", 1)[0] if "." in key else ""
        where = f"keys of {parent}" if parent else f"the top-level keys are {allowed}"
        value = OmegaConf.select(cfg, key)
        return f"{key}={value} is not allowed: not a configuration key ({where})"
    to_object(cfg)
    return None


def check_tracking(cfg: DictConfig) -> str | None:
    """The one-line error when the job's tracking store is unusable, or None."""
    from cps_bench.records import tracking

    if not cfg.tracking.enabled:
        return None
    why = tracking.check_uri(cfg.tracking.uri)
    return None if why is None else f"tracking.uri={cfg.tracking.uri} is not allowed: {why}"


def expand(
    overrides: list[str], multirun: bool, hydra_args: list[str] | tuple[str, ...] = ()
) -> list[list[str]]:
    """Every job's overrides (a single one unless ``multirun``).

    A multirun crosses the command line with the sweeper's ``params`` and, for
    ``hydra/sweeper=grids`` (named experiments), with each of its ``grids``.
    ``hydra_args`` are the command line's ``hydra/sweeper=...`` and ``hydra.sweeper.*``
    overrides (a grid given on the command line is checked like one in a yaml).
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
    sweeper = compose([*first, *hydra_args], return_hydra=True).hydra.sweeper
    params = dict(sweeper.get("params") or {})
    grids = list(sweeper.get("grids") or [])
    return expand_grids(overrides, grids or None, params)


def precheck(argv: list[str], *, store: bool = True) -> str | None:
    """The one-line error for the first bad job of the command line, or None.

    Checks every job's values and keys, the ``hydra/<group>`` choices and, with
    ``store``, that the tracking store can be used (scheme, writable path, server up) and
    that the output folder (``hydra.run.dir`` / ``hydra.sweep.dir``) can be written and has
    room for every job's outputs (:func:`check_output`).
    The jobs of a command line found good are noted in :data:`cps_bench.config.schema.PRECHECKED`.
    """
    from cps_bench.records import storage

    overrides, multirun, info = split_args(argv)
    if info:
        return None
    need = 0
    try:
        if _hydra_groups(argv):
            compose(_hydra_groups(argv), return_hydra=True)
        jobs = expand(overrides, multirun, _sweeper_args(argv))
        uris: dict[str, DictConfig] = {}
        for job in jobs:
            cfg = compose(job)
            err = check_job(cfg)
            if err is not None:
                return err
            need += storage.job_bytes(to_object(cfg))
            uris.setdefault(f"{cfg.tracking.uri}|{cfg.tracking.enabled}", cfg)
    except ConfigError as exc:
        return str(exc)
    except Exception as exc:  # Hydra's composition and override-parser errors
        return _one_line(exc, overrides)
    if store:
        for cfg in uris.values():
            err = check_tracking(cfg)
            if err is not None:
                return err
        err = check_output(argv, jobs[0], multirun, need)
        if err is not None:
            return err
    if multirun and not _hydra_keys(jobs):
        config.PRECHECKED.update(tuple(job) for job in jobs)
    return None


def output_folder(argv: list[str], job: list[str], multirun: bool) -> tuple[str, Path]:
    """``(setting, folder)``: the setting naming the command's output folder
    (``hydra.sweep.dir`` for a multirun, else ``hydra.run.dir``; ``key=value`` when the
    command line gives it), and the folder to check: the value itself, or the part of it
    before its first interpolation (``multirun/paper/${now:...}``: ``multirun/paper``)."""
    from cps_bench.config.schema import compose

    key = "hydra.sweep.dir" if multirun else "hydra.run.dir"
    raw, setting = None, key
    for a in argv:
        k, eq, v = a.partition("=")
        if eq and k.lstrip("+") == key:
            raw, setting = v, f"{key}={v}"
    if raw is None:
        hydra = compose([*job, *_hydra_groups(argv)], return_hydra=True).hydra
        raw = str(OmegaConf.to_container(hydra, resolve=False)[key.split(".")[1]]["dir"])
    static = raw.split("${", 1)[0]
    if "${" in raw and not static.endswith("/"):
        static = str(Path(static).parent) if static else ""
    return setting, Path(static or ".")


def check_output(argv: list[str], job: list[str], multirun: bool, need: int) -> str | None:
    """The one-line error when the output folder cannot be written or has less free space
    than the jobs' outputs (``need`` bytes), naming ``hydra.run.dir`` / ``hydra.sweep.dir``;
    a warning line when they take more than half of it. Leaves no folder behind."""
    from cps_bench.config.base import warn_once
    from cps_bench.records import storage

    key, folder = output_folder(argv, job, multirun)
    err, warn = storage.check(folder, need, keep=False)
    if err is not None:
        return f"{key} is not allowed: {err}"
    if warn is not None:
        warn_once(f"{key}: {warn}")
    return None


def _hydra_keys(jobs: list[list[str]]) -> bool:
    """Whether a job sets ``hydra.*`` or a ``hydra/`` group (composed with Hydra's own
    config, which :func:`compose` leaves out)."""
    return any(o.lstrip("+~").startswith("hydra") for job in jobs for o in job)


def _sweep_key(overrides: list[str]) -> list[str]:
    return sorted(o for o in overrides if not o.split("=", 1)[0].lstrip("+~").startswith("sweep."))


def previous_sweep(overrides: list[str], root: Path) -> Path | None:
    """The latest sweep directory under ``root`` started by the same command line."""
    key = _sweep_key(overrides)
    found = []
    for path in root.glob(f"*/*/{SWEEP_FILE}"):
        try:
            info = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        if _sweep_key(info.get("overrides", [])) == key:
            found.append((info.get("started", 0.0), path.parent))
    return max(found)[1] if found else None


def prepare(argv: list[str]) -> tuple[list[str], str | None]:
    """The command line for Hydra and its one-line error (None if it is good).

    ``sweep.resume=true`` is the launcher's option, not the job's: it is taken off the
    command line and, unless ``hydra.sweep.dir`` is given, replaced by the directory of
    the latest sweep of the same command under ``multirun/`` (its finished jobs are
    skipped by the jobs themselves).
    """
    resume, rest = False, []
    for a in argv:
        if a.split("=", 1)[0] == RESUME_KEY:
            value = a.split("=", 1)[1].lower() if "=" in a else ""
            if value not in ("true", "false"):
                return argv, f"{a} is not allowed: {RESUME_KEY} is true or false"
            resume = value == "true"
        else:
            rest.append(a)
    err = precheck(rest)
    if err is not None or not resume:
        return rest, err
    overrides, multirun, _ = split_args(rest)
    if not multirun:
        return rest, f"{RESUME_KEY}=true is not allowed: it resumes a sweep (add -m)"
    if any(a.startswith("hydra.sweep.dir=") for a in rest):
        return rest, None
    prev = previous_sweep(overrides, Path("multirun"))
    if prev is None:
        print(f"[cps_bench] {RESUME_KEY}=true: no earlier sweep of this command in multirun/")
        return rest, None
    print(f"[cps_bench] resuming the sweep in {prev}", flush=True)
    return [*rest, f"hydra.sweep.dir={prev}"], None
