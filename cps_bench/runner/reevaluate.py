"""Evaluate-only runs: ``cps-bench evaluate <job dir> [overrides] [--out DIR]``.

Re-evaluates the controller of a finished job — a trained policy (``policy.pt`` with its
frozen observation normaliser) or a fixed baseline (``algo=none``) — under other scenarios,
magnitudes, channel or plant parameters (cross-evaluation), e.g.::

    cps-bench evaluate outputs/2026-12-13/10-00-00_mpc_ppo_lya_s0 attack.bias=1.0
    cps-bench evaluate <job dir> channel.p_drop=0.3 'eval.heldout=[]'

The configuration is the job's own (``.hydra/overrides.yaml`` composed again, then any
value whose default has changed since the job ran is taken from its ``.hydra/config.yaml``)
with the new overrides on top. A job with a calibrated detector keeps its calibration
(``detector_calibration.json``) unless an override touches ``detector``. Training-phase
KPIs (``train_time_s``, ``train_cpu_s``, ``cpu_pct`` of a trained job) are the source's.
With no overrides the KPIs of ``eval/kpis.csv`` are reproduced exactly, except the
measured compute times (``step_time_*``, a baseline's ``cpu_pct``).

What an override may change (:func:`check_overrides`): the scenarios (``eval.scenarios``,
``eval.heldout``), the evaluation's budget and draws (``eval.*``), the attacks' magnitudes
and windows (``attack.*`` but ``attack.name``), the plant, channel, disturbance and
episode (``plant``, ``channel``, ``disturbance``, ``episode``), the detector, the KPIs'
settings (``kpi.*``), ``tracking.*`` and ``threads``. An override the run cannot honour —
one that would change the source's policy or controller (``algo``, ``controller``,
``seed``, ``seeds``), its training (``train``, ``reward``, ``debug``, ``experiment``), the
scenario set other than through ``eval.*`` (``attack=<type>``, ``attack.name``), an
``attack.*_range`` with nominal magnitudes, or Hydra's settings (``hydra.*``) — stops the
run with one line saying what to use instead. The KPIs are printed beside the source's
(its ``eval/kpis.csv``) with the relative change, per scenario row both evaluated
(:func:`against_source`).

Output: a new job directory (default ``outputs/reeval/<date>/<time>_<run name>``) with
``.hydra/config.yaml`` and ``overrides.yaml``, ``source.json`` (where it came from),
``eval/``, ``plots/`` and a copy of ``policy.pt``, so it can itself be re-evaluated or
read by the report; and an MLflow run ``<run name>__reeval`` tagged ``source_run_id``,
``source_job_dir`` and ``reeval_overrides``.
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import time
from pathlib import Path

import torch
import yaml
from omegaconf import DictConfig, OmegaConf

from cps_bench.config.schema import ConfigError, to_object
from cps_bench.records import atomic

TRAINING_KPIS = ("train_time_s", "train_cpu_s", "cpu_pct")


class ReevalError(Exception):
    """A bad command line: the message is the one line after ``error: ``."""


def _fail(key: str, value: object, why: str) -> ReevalError:
    return ReevalError(f"{key}={value} is not allowed: {why}")


def parse_args(argv: list[str]) -> tuple[Path, list[str], Path | None]:
    """``(job dir, overrides, --out)`` from the command line."""
    out, rest, it = None, [], iter(argv)
    for a in it:
        if a == "--out" or a.startswith("--out="):
            value = a.split("=", 1)[1] if "=" in a else next(it, "")
            if not value:
                raise _fail("--out", "", "needs a directory")
            out = Path(value)
        elif a.startswith("-"):
            raise _fail(a, "", "unknown option (usage: <job dir> [overrides] [--out DIR])")
        else:
            rest.append(a)
    if not rest:
        raise ReevalError("job_dir= is not allowed: give the job directory to re-evaluate")
    job_dir, overrides = Path(rest[0]), rest[1:]
    if not job_dir.is_dir():
        raise _fail("job_dir", job_dir, "not a directory")
    if not (job_dir / ".hydra" / "config.yaml").is_file():
        raise _fail("job_dir", job_dir, "not a job directory (no .hydra/config.yaml)")
    bad = [o for o in overrides if "=" not in o]
    if bad:
        raise _fail(bad[0], "", "an override is key=value")
    return job_dir, overrides, out


_SCENARIOS = (
    "an evaluate-only run evaluates its suite of scenarios, each with its own attack type; "
    "choose them with eval.scenarios=[...] (attack types) or eval.heldout=[...] (held-out "
    "scenarios)"
)
_NEW_JOB = "a new one is a new job (cps-bench run ...)"
REFUSED_KEYS: dict[str, str] = {"attack": _SCENARIOS, "attack.name": _SCENARIOS}
"""Override keys an evaluate-only run refuses (``attack=<type>``, the group; its other keys
are honoured), with why and what to use instead."""
REFUSED: dict[str, str] = {
    "algo": f"an evaluate-only run scores the source job's policy as it was trained; {_NEW_JOB}",
    "controller": f"an evaluate-only run scores the source job's controller; {_NEW_JOB}",
    "seed": (
        "the seed is the source job's (its policy, controller and detector calibration); "
        "other evaluation draws: eval.seed_offset=..."
    ),
    "seeds": "a seed set is trained together; evaluate each seed's job directory (<job>/seed_<k>)",
    "reward": "the reward acts in training only (no KPI uses it); an evaluate-only run does not train",
    "train": "training settings; an evaluate-only run does not train",
    "debug": (
        "a debug budget sets training keys too; the evaluation's budget is eval.episodes=... "
        "and eval.timing_steps=..."
    ),
    "experiment": "an experiment is a sweep of new jobs (cps-bench run -m experiment=...)",
    "hydra": "an evaluate-only run is no Hydra job; its output directory is --out DIR",
}
"""Config nodes an evaluate-only run refuses (the group and every key under it), with why and
what to use instead; every key of the config outside these and :data:`REFUSED_KEYS` is
honoured."""


def check_overrides(overrides: list[str]) -> None:
    """Raise :class:`ReevalError` for the first override the run cannot honour
    (:data:`REFUSED_KEYS`, :data:`REFUSED`)."""
    for o in overrides:
        raw, _, value = o.partition("=")
        key = raw.lstrip("+~")
        if key in REFUSED_KEYS:
            raise _fail(key, value, REFUSED_KEYS[key])
        for refused, why in REFUSED.items():
            if key == refused or key.startswith((f"{refused}.", f"{refused}/")):
                raise _fail(key, value, why)


def _check_ranges(dcfg: DictConfig, overrides: list[str]) -> None:
    """``attack.*_range`` only acts with ``attack.magnitudes=random``."""
    if dcfg.attack.magnitudes == "random":
        return
    for o in overrides:
        raw, _, value = o.partition("=")
        key = raw.lstrip("+~")
        if key.startswith("attack.") and key.endswith("_range"):
            raise _fail(
                key, value, "the evaluation applies the nominal magnitudes (attack.bias, "
                "attack.rate, ...); a range acts with attack.magnitudes=random only"
            )  # fmt: skip


def _flat(node, prefix: str = "") -> dict[str, object]:
    if isinstance(node, dict):
        out: dict[str, object] = {}
        for k, v in node.items():
            out.update(_flat(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: node}


def _touched(key: str, overrides: list[str]) -> bool:
    """Whether an override sets ``key`` or a group/node above it."""
    for o in overrides:
        k = o.split("=", 1)[0].lstrip("+~")
        if key == k or key.startswith(f"{k}.") or k.startswith(f"{key}."):
            return True
    return False


def compose_job(job_dir: Path, overrides: list[str]) -> tuple[DictConfig, list[str]]:
    """The job's config with ``overrides`` on top, and the job's own overrides."""
    from cps_bench.config.schema import compose
    from cps_bench.runner.cli import _one_line, check_job

    check_overrides(overrides)
    ov_path = job_dir / ".hydra" / "overrides.yaml"
    original = (
        [str(o) for o in (yaml.safe_load(ov_path.read_text()) or [])] if ov_path.is_file() else []
    )
    stored = yaml.safe_load((job_dir / ".hydra" / "config.yaml").read_text()) or {}
    try:
        dcfg = compose([*original, *overrides])
        err = check_job(dcfg)
    except ConfigError as exc:
        raise ReevalError(str(exc)) from None
    except Exception as exc:  # Hydra's composition and override-parser errors
        raise ReevalError(_one_line(exc)) from None
    if err is not None:
        raise ReevalError(err)
    _check_ranges(dcfg, overrides)
    now = _flat(OmegaConf.to_container(compose(original), resolve=True))
    for key, value in _flat(stored).items():  # defaults changed since the job ran
        if key in now and now[key] != value and not _touched(key, overrides):
            OmegaConf.update(dcfg, key, value, merge=False)
    return dcfg, original


def _policy(job_dir: Path, cfg):
    """``(policy, norm_state)`` of a trained job; ``(None, None)`` for a baseline."""
    if cfg.algo.name == "none":
        return None, None
    path = job_dir / "policy.pt"
    if not path.is_file():
        raise _fail(
            "job_dir", job_dir, f"no policy.pt (a trained algo={cfg.algo.name} job's policy)"
        )
    from cps_bench.agents.training import load_policy
    from cps_bench.controllers.assembly import make_env
    from cps_bench.controllers.base import controller_of

    try:
        policy, norm_state = load_policy(path, cfg)
    except ValueError as exc:
        raise _fail("job_dir", job_dir, str(exc)) from None
    probe = make_env(cfg, 1, detector={"threshold": 1.0, "sigma": 1.0})  # shapes only
    want = int(controller_of(probe).norm.sum.numel())
    got = int(norm_state["sum"].numel())
    if got != want:
        raise _fail(
            "overrides", "", f"the policy observes {got} normalised features, this config gives "
            f"{want} (an override changed the observation: controller.obs or detector)"
        )  # fmt: skip
    return policy, norm_state


def _detector(job_dir: Path, cfg, overrides: list[str], out_dir: Path, say):
    """The source's detector calibration (unless ``detector`` is overridden), else a new one."""
    from cps_bench.evaluation.detection import CALIBRATION_FILE, Calibration, calibrate_run

    if cfg.detector.name == "none":
        return cfg
    path = job_dir / CALIBRATION_FILE
    if path.is_file() and not _touched("detector", overrides):
        cal = Calibration(**json.loads(path.read_text()))
        cal.save(out_dir / CALIBRATION_FILE)
        say(f"[cps_bench] detector calibration of the source: threshold={cal.threshold:.4g}")
        return cal.apply(cfg)
    return calibrate_run(cfg, out_dir, None, say)


def _source_training(job_dir: Path, algo: str) -> dict[str, float]:
    from cps_bench.report.build import read_kpis

    path = job_dir / "eval" / "kpis.csv"
    if algo == "none" or not path.is_file():
        return {}
    row = read_kpis(path).get("all", {})
    return {k: row[k] for k in TRAINING_KPIS if k in row}


COMPARED = ("mse", "iae", "rei", "t_rec_s")
"""The KPIs :func:`against_source` prints beside the source's."""


def _change(now: float, before: float) -> str:
    """The relative change ``now / before - 1`` in per cent, as text."""
    if not (math.isfinite(now) and math.isfinite(before)):
        return "n/a"
    if before == 0:
        return "+0.0%" if now == 0 else "n/a"
    return f"{100.0 * (now - before) / abs(before):+.1f}%"


def against_source(job_dir: Path, rows: list[dict], eval_cfg: dict, keys=COMPARED) -> str | None:
    """This run's KPIs beside the source job's (its ``eval/kpis.csv``), as aligned text.

    One line per scenario row both evaluated, with ``keys`` (source, this run, the relative
    change); ``all`` and ``all_heldout`` only when they average the same scenarios
    (``eval.scenarios``, ``eval.heldout`` equal to the source's). None when the source has
    no readable ``eval/kpis.csv``.
    """
    from cps_bench.report.build import read_kpis

    try:
        source = read_kpis(job_dir / "eval" / "kpis.csv")
    except (OSError, ValueError):
        return None
    stored = yaml.safe_load((job_dir / ".hydra" / "config.yaml").read_text()) or {}
    src_eval = stored.get("eval") or {}
    same = {
        "all": list(src_eval.get("scenarios") or []) == list(eval_cfg["scenarios"]),
        "all_heldout": list(src_eval.get("heldout") or []) == list(eval_cfg["heldout"]),
    }
    head = f"{'scenario':<13}" + "".join(
        f"{f'{k} src':>12}{f'{k} now':>12}{'change':>9}" for k in keys
    )
    lines, left_out = [head], []
    for row in rows:
        sc = row["scenario"]
        if sc not in source or not same.get(sc, True):
            left_out.append(sc)
            continue
        cells = [f"{sc:<13}"]
        for k in keys:
            before, now = float(source[sc].get(k, math.nan)), float(row.get(k, math.nan))
            cells.append(f"{before:>12.4g}{now:>12.4g}{_change(now, before):>9}")
        lines.append("".join(cells))
    if left_out:
        lines.append(f"(not compared: {', '.join(left_out)}: not evaluated by the source, "
                     "or over other scenarios)")  # fmt: skip
    return "\n".join(lines)


def default_out(name: str) -> Path:
    return (
        Path("outputs")
        / "reeval"
        / time.strftime("%Y-%m-%d")
        / f"{time.strftime('%H-%M-%S')}_{name}"
    )


def _write_job_files(out_dir: Path, dcfg: DictConfig, overrides: list[str], source: dict) -> None:
    hydra_dir = out_dir / ".hydra"
    atomic.write_text(hydra_dir / "config.yaml", OmegaConf.to_yaml(dcfg, resolve=True))
    atomic.write_text(hydra_dir / "overrides.yaml", yaml.safe_dump(overrides))
    atomic.write_text(out_dir / "source.json", json.dumps(source, indent=2) + "\n")


def reevaluate(job_dir: Path, overrides: list[str], out_dir: Path | None = None, say=print) -> Path:
    """Re-evaluate the job in ``job_dir`` under ``overrides`` into a new directory (returned)."""
    from cps_bench import run
    from cps_bench.envs.draws import seed_everything
    from cps_bench.records import jobs, tracking

    dcfg, original = compose_job(job_dir, overrides)
    try:
        cfg = to_object(dcfg)
    except ConfigError as exc:
        raise ReevalError(str(exc)) from None
    policy, norm_state = _policy(job_dir, cfg)
    name = run.run_name(cfg)
    out_dir = Path(out_dir) if out_dir is not None else default_out(name)
    if (out_dir / "eval" / "kpis.csv").exists():
        raise _fail("--out", out_dir, "holds an evaluation already")
    source_state = jobs.read_state(job_dir) or {}
    source = {
        "source_job_dir": str(job_dir.resolve()),
        "source_run_id": source_state.get("run_id") or "",
        "overrides": overrides,
        "source_overrides": original,
    }
    _write_job_files(out_dir, dcfg, [*original, *overrides], source)
    if policy is not None:
        with atomic.replacing(out_dir / "policy.pt") as tmp:
            shutil.copy2(job_dir / "policy.pt", tmp)
    torch.set_num_threads(cfg.threads)
    seed_everything(cfg.seed)
    say(
        f"[cps_bench] re-evaluating {job_dir} -> {out_dir}"
        + (f" with {' '.join(overrides)}" if overrides else "")
    )
    uri = cfg.tracking.uri or tracking.default_uri()
    tags = {
        **run.job_tags(cfg, out_dir, jobs.config_hash(dcfg)),
        "source_run_id": source["source_run_id"],
        "source_job_dir": source["source_job_dir"],
        "reeval_overrides": " ".join(overrides),
    }
    params = tracking.flatten(OmegaConf.to_container(dcfg, resolve=True))
    with tracking.Tracker(uri, cfg.tracking.experiment, f"{name}__reeval", params=params,
                          tags=tags, enabled=cfg.tracking.enabled) as tr:  # fmt: skip
        cfg = _detector(job_dir, cfg, overrides, out_dir, say)
        trained = run.Trained(policy, norm_state, **_source_training(job_dir, cfg.algo.name))
        ev = run.evaluate_phase(cfg, trained)
        run.log_results(tr, ev, out_dir, name)
        tr.log_artifact(out_dir / "source.json")
        table = against_source(job_dir, ev.rows, OmegaConf.to_container(dcfg.eval, resolve=True))
        if table is not None:
            say(f"[cps_bench] against the source run ({job_dir / 'eval' / 'kpis.csv'}):\n{table}")
        if tr.run_id:
            say(
                f"[cps_bench] MLflow run {tr.run_id} in {uri} (source run {source['source_run_id'] or '?'})"
            )
    jobs.write_state(out_dir, status="FINISHED", name=name, run_id=tr.run_id, ended=time.time(),
                     mse=float(ev.all_row["mse"]), source=source)  # fmt: skip
    return out_dir


USAGE = """usage: cps-bench evaluate <job dir> [key=value ...] [--out DIR]

Evaluate the controller of a finished job again (a trained policy or a fixed baseline),
under other scenarios, magnitudes, channel or plant parameters, e.g.

  cps-bench evaluate <job dir> 'eval.scenarios=[fdi]' 'eval.heldout=[replay]'
  cps-bench evaluate <job dir> channel.p_drop=0.3 --out outputs/reeval/p_drop_0.3

The job's own configuration with the overrides on top; the scenarios are chosen by
eval.scenarios and eval.heldout (attack=<type> is refused). An override that would change
the job's controller or its training (algo, controller, seed, seeds, train, reward, debug,
experiment) or Hydra's settings stops with one line saying what to use instead. Writes a
new job directory (default outputs/reeval/<date>/<time>_<run name>) and prints its KPIs,
then beside the source's with the relative change."""


def cli(argv: list[str] | None = None) -> None:
    """The command line; bad input and faults (an unreadable policy.pt, a full disk, SIGINT
    or SIGTERM: the run KILLED) end in one ``error: ...`` line and exit status 2."""
    from cps_bench.records import faults

    args = sys.argv[1:] if argv is None else list(argv)
    if any(a in ("-h", "--help") for a in args):
        print(USAGE)
        sys.exit(0)
    out = None
    try:
        with faults.signals_raise():
            job_dir, overrides, out = parse_args(args)
            reevaluate(job_dir, overrides, out, say=lambda m: print(m, flush=True))
    except ReevalError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(faults.EXIT_FAULT)
    except BaseException as exc:
        if faults.is_interrupt(exc):
            line = (
                f"interrupted by {faults.signal_name(exc)}: the evaluation stopped, its run KILLED"
            )
        elif (err := faults.storage_error(exc)) is not None:
            line = f"{faults.describe(err)}: the evaluation stopped, its run FAILED"
        else:
            raise
        where = f"; kept in {out}: {', '.join(faults.kept(out)) or 'nothing'}" if out else ""
        print(f"error: {line}{where}", file=sys.stderr, flush=True)
        sys.exit(faults.EXIT_FAULT)


if __name__ == "__main__":  # python -m cps_bench.runner.reevaluate <job dir> [overrides]
    cli()
