"""The steps of a job that a single run (:mod:`cps_bench.run`) and a seed set
(:mod:`cps_bench.runner.seedset`) share: the run's name and tags, the training curves file, the
results logged and written, the storage check, the end state in ``job.json`` and the
earlier run of the same configuration a sweep skips to."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from cps_bench.config.schema import Config
from cps_bench.records import atomic, faults, jobs, storage


def say(msg: str) -> None:
    print(msg, flush=True)


def run_name(cfg: Config) -> str:
    det = cfg.detector
    tail = "" if det.name == "none" else f"__{det.name}-{det.response}"
    ctrl = cfg.controller.name + ("-oracle" if cfg.controller.oracle else "")
    return f"{ctrl}__{cfg.algo.name}__{cfg.reward.name}{tail}__s{cfg.seed}"


def write_curves(curves: dict[str, list[tuple[int, float]]], path: Path) -> Path:
    """Training curves as ``frames,name,value`` rows (read by the sweep report); atomic."""
    with atomic.open_atomic(path, "w") as f:
        f.write("frames,name,value\n")
        for name, points in curves.items():
            for frames, value in points:
                f.write(f"{int(frames)},{name},{float(value)!r}\n")
    return path


@dataclass
class Trained:
    """What the training phase hands to the evaluation (nothing for ``algo=none``)."""

    policy: Any = None
    norm_state: dict | None = None
    train_time_s: float = 0.0
    cpu_pct: float = float("nan")
    train_cpu_s: float = 0.0  # CPU seconds of the training process (all its threads)
    batched_policy: Any = None  # a seed set's policy of all its seeds (cps_bench.runner.seedset)


def job_tags(cfg: Config, job_dir: Path, chash: str) -> dict[str, str]:
    """Tags of a job's run: what it compares, where it ran (host, pid), its config hash."""
    return {
        "controller": cfg.controller.name,
        "algo": cfg.algo.name,
        "reward": cfg.reward.name,
        "seed": str(cfg.seed),
        "job_dir": str(job_dir),
        "config_hash": chash,
        **jobs.process_identity(),
    }


def kpi_line(row: dict) -> str:
    """The ``all`` KPIs in one line (the description of the job's MLflow run)."""
    keys = ("mse", "iae", "rei", "mam", "t_rec_s", "step_time_mean_ms", "train_cpu_s")
    return "all: " + ", ".join(f"{k}={row[k]:.3g}" for k in keys if k in row)


def log_results(tr, ev, job_dir: Path, name: str) -> None:
    """The evaluation's numbers and files, the small, precious ones first (a full disk then
    loses the least): the KPI table printed and logged as metrics, ``eval/kpis.csv`` written
    and logged, then ``roc.csv``, ``trajectories.csv``, the plots, the config."""
    from cps_bench.evaluation.evaluate import (
        format_table,
        write_kpis,
        write_roc,
        write_trajectories,
    )
    from cps_bench.evaluation.plots import plot_run

    say(format_table(ev.rows))
    tr.log_metrics(
        {
            f"kpi/{row['scenario']}/{k}": float(v)
            for row in ev.rows
            for k, v in row.items()
            if k != "scenario"
        }
    )
    tr.set_tags({"mlflow.note.content": kpi_line(ev.all_row)})
    if tr.run_id and not tr.not_logged:
        jobs.write_state(job_dir, kpis_logged=True)  # named by a full disk's line
    eval_dir = job_dir / "eval"
    tr.log_artifact(write_kpis(ev, eval_dir), "eval")
    roc = write_roc(ev, eval_dir)
    if roc is not None:
        tr.log_artifact(roc, "eval")
    tr.log_artifact(write_trajectories(ev, eval_dir), "eval")
    for fig in plot_run(ev, job_dir / "plots", name):
        tr.log_artifact(fig, "plots")
    if (job_dir / ".hydra").is_dir():
        tr.log_artifacts(job_dir / ".hydra", "config")


def check_storage(cfg: Config, job_dir: Path, key: str, seeds: int | None = None) -> None:
    """The job directory is written to and its outputs fit the free space, before any work;
    else a :class:`~cps_bench.records.faults.Fault` naming ``key`` (``hydra.run.dir=<dir>``)."""
    err, _ = storage.check(job_dir, storage.job_bytes(cfg, seeds))
    if err is not None:
        raise faults.Fault(f"{key} is not allowed: {err}")


def tracking_uri(cfg: Config) -> str:
    """The job's MLflow store: ``tracking.uri``, else the project's default store."""
    from cps_bench.records import tracking

    return cfg.tracking.uri or tracking.default_uri()


def finish_state(job_dir: Path, tr, row: dict, wall_s: float) -> None:
    """``job.json`` FINISHED with the job's numbers; says what the tracking store missed."""
    not_logged = list(tr.not_logged)
    if not_logged:
        say(
            f"[cps_bench] tracking store unreachable: not logged: {'; '.join(not_logged)} "
            f"(files kept in {job_dir}; log them later with cps-bench sync)"
        )
    jobs.write_state(job_dir, status="FINISHED", ended=time.time(), duration_s=wall_s,
                     mse=float(row["mse"]), run_id=tr.run_id, not_logged=not_logged,
                     synced=not not_logged)  # fmt: skip


def finished_before(dcfg: DictConfig, job_dir: Path, parent: str | None) -> dict | None:
    """The earlier FINISHED run of this very configuration in this sweep, if any."""
    from cps_bench.records import tracking

    chash = jobs.config_hash(dcfg)
    state = jobs.read_state(job_dir) or {}
    ok_on_disk = state.get("status") in jobs.DONE and state.get("config_hash") == chash
    if not dcfg.tracking.enabled or parent is None:
        return state if ok_on_disk and (job_dir / "eval" / "kpis.csv").is_file() else None
    uri = dcfg.tracking.uri or tracking.default_uri()
    try:
        return tracking.find_finished(uri, dcfg.tracking.experiment, parent, chash)
    except Exception as exc:
        if not tracking.is_outage(exc):
            raise
        return None  # the store is away: run the job (its files will be synced later)
