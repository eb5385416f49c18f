"""Entry point: ``python -m cps_bench.run [overrides]`` (a Hydra app, ``conf/config.yaml``).

validate → seed → build → (train) → evaluate → write ``eval/*.csv`` → plots → track.

Examples:
    python -m cps_bench.run controller=mpc algo=none
    python -m cps_bench.run controller=pid algo=ppo reward=lya
    python -m cps_bench.run -m algo=ppo,ddpg reward=exp,pro,lya,lin
"""

from __future__ import annotations

import contextlib
import json
import signal
import sys
import threading
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from cps_bench import jobs, seedset
from cps_bench.config import CONF_DIR, Config, ConfigError, to_object
from cps_bench.envs.draws import seed_everything


def say(msg: str) -> None:
    print(msg, flush=True)


def run_name(cfg: Config) -> str:
    det = cfg.detector
    tail = "" if det.name == "none" else f"__{det.name}-{det.response}"
    ctrl = cfg.controller.name + ("-oracle" if cfg.controller.oracle else "")
    return f"{ctrl}__{cfg.algo.name}__{cfg.reward.name}{tail}__s{cfg.seed}"


def write_curves(curves: dict[str, list[tuple[int, float]]], path: Path) -> Path:
    """Training curves as ``frames,name,value`` rows (read by the sweep report)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w") as f:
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
    batched_policy: Any = None  # a seed set's policy of all its seeds (cps_bench.seedset)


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


def train_phase(cfg: Config, job_dir: Path, tr) -> Trained:
    """Train the agent of ``cfg.algo`` (no-op for ``algo=none``); log policy and curves."""
    if cfg.algo.name == "none":
        return Trained()
    from cps_bench.monitor import CPUMonitor
    from cps_bench.training import train

    say(f"[cps_bench] training {cfg.algo.name} for {cfg.train.total_frames} frames")
    with CPUMonitor(interval=1.0) as mon:
        result = train(cfg, job_dir=job_dir, tracker=tr)
    tr.log_artifact(result.policy_path)
    tr.log_artifact(write_curves(result.curves, job_dir / "train" / "curves.csv"), "train")
    return Trained(result.policy, result.norm_state, result.train_time_s, result.cpu_pct, mon.cpu_s)


def evaluate_phase(cfg: Config, trained: Trained):
    """The evaluation suite on the trained (or configured) controller."""
    from cps_bench.evaluate import evaluate
    from cps_bench.monitor import CPUMonitor

    say(
        f"[cps_bench] evaluating on {', '.join(cfg.eval.scenarios)} "
        f"({cfg.eval.episodes} episodes each)"
    )
    with CPUMonitor() as mon:
        ev = evaluate(
            cfg,
            policy=trained.policy,
            norm_state=trained.norm_state,
            train_time_s=trained.train_time_s,
            cpu_pct=trained.cpu_pct,
            train_cpu_s=trained.train_cpu_s,
            progress=say,
        )
    if cfg.algo.name == "none":  # no training phase: cpu_pct of the evaluation
        for row in ev.rows:
            row["cpu_pct"] = mon.mean_pct
    return ev


def kpi_line(row: dict) -> str:
    """The ``all`` KPIs in one line (the description of the job's MLflow run)."""
    keys = ("mse", "iae", "rei", "mam", "t_rec_s", "step_time_mean_ms", "train_cpu_s")
    return "all: " + ", ".join(f"{k}={row[k]:.3g}" for k in keys if k in row)


def log_results(tr, ev, job_dir: Path, name: str) -> None:
    """Files of the evaluation into ``job_dir``, their numbers and copies into the run."""
    from cps_bench.evaluate import format_table, write_csvs
    from cps_bench.plots import plot_run

    traj_path, kpi_path = write_csvs(ev, job_dir / "eval")
    figures = plot_run(ev, job_dir / "plots", name)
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
    tr.log_artifact(traj_path, "eval")
    tr.log_artifact(kpi_path, "eval")
    if (job_dir / "eval" / "roc.csv").is_file():
        tr.log_artifact(job_dir / "eval" / "roc.csv", "eval")
    for fig in figures:
        tr.log_artifact(fig, "plots")
    if (job_dir / ".hydra").is_dir():
        tr.log_artifacts(job_dir / ".hydra", "config")


def execute(dcfg: DictConfig, job_dir: Path, *, parent: str | None = None) -> dict:
    """Run one job into ``job_dir``; return the ``all`` KPI row.

    ``<job_dir>/job.json`` follows the job (RUNNING, then FINISHED with its numbers);
    a job whose tracking store went away finishes all the same and lists in it what was
    not logged (``python -m cps_bench.sync`` logs it later).
    """
    from cps_bench import tracking
    from cps_bench.detection import calibrate_run

    cfg = to_object(dcfg)
    torch.set_num_threads(cfg.threads)
    seed_everything(cfg.seed)
    name = run_name(cfg)
    uri = cfg.tracking.uri or tracking.default_uri()
    chash = jobs.config_hash(dcfg)
    t_job = time.perf_counter()
    jobs.write_state(job_dir, status="RUNNING", name=name, config_hash=chash, started=time.time(),
                     uri=uri, experiment=cfg.tracking.experiment, parent_run_id=parent,
                     **jobs.process_identity())  # fmt: skip
    say(f"[cps_bench] {name} -> {job_dir}")
    params = tracking.flatten(OmegaConf.to_container(dcfg, resolve=True))
    with tracking.Tracker(
        uri,
        cfg.tracking.experiment,
        name,
        params=params,
        tags=job_tags(cfg, job_dir, chash),
        parent_run_id=parent,
        enabled=cfg.tracking.enabled,
    ) as tr:
        jobs.write_state(job_dir, run_id=tr.run_id)
        cfg = calibrate_run(cfg, job_dir, tr, say)  # detector threshold (no-op without one)
        trained = train_phase(cfg, job_dir, tr)
        t_eval = time.perf_counter()
        ev = evaluate_phase(cfg, trained)
        eval_s = time.perf_counter() - t_eval
        log_results(tr, ev, job_dir, name)
        tr.log_metrics(
            {
                "job/wall_time_s": time.perf_counter() - t_job,
                "job/eval_time_s": eval_s,
                "job/tracking_overhead_s": tr.overhead_s,
            }
        )
        if tr.run_id:
            say(f"[cps_bench] MLflow run {tr.run_id} in {uri}")
    timing = {
        "wall_time_s": time.perf_counter() - t_job,
        "train_time_s": trained.train_time_s,
        "train_cpu_s": trained.train_cpu_s,
        "eval_time_s": eval_s,
        "tracking_overhead_s": tr.overhead_s,
    }
    (job_dir / "timing.json").write_text(json.dumps(timing, indent=2))
    _finish_state(job_dir, tr, ev.all_row, timing["wall_time_s"])
    return ev.all_row


def _finish_state(job_dir: Path, tr, row: dict, wall_s: float) -> None:
    not_logged = list(tr.not_logged)
    if not_logged:
        say(
            f"[cps_bench] tracking store unreachable: not logged: {'; '.join(not_logged)} "
            f"(files kept in {job_dir}; log them later with python -m cps_bench.sync)"
        )
    jobs.write_state(job_dir, status="FINISHED", ended=time.time(), duration_s=wall_s,
                     mse=float(row["mse"]), run_id=tr.run_id, not_logged=not_logged,
                     synced=not not_logged)  # fmt: skip


@contextlib.contextmanager
def sigterm_as_exit():
    """Turn SIGTERM (a launcher's timeout, ``kill``) into ``SystemExit`` while a job runs.

    The job's tracker then ends its MLflow run FAILED instead of leaving it RUNNING.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def finished_before(dcfg: DictConfig, job_dir: Path, parent: str | None) -> dict | None:
    """The earlier FINISHED run of this very configuration in this sweep, if any."""
    from cps_bench import tracking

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


def sweep_job(dcfg: DictConfig, job_dir: Path, job_num: int, sweep_dir: Path) -> float:
    """One job of a multirun: skipped when it already FINISHED, never fatal to the sweep."""
    from cps_bench.sweep import parent_run_id

    parent = parent_run_id(sweep_dir)
    if seedset.is_set(dcfg):
        return set_job(dcfg, job_dir, job_num, parent)
    done = finished_before(dcfg, job_dir, parent)
    if done is not None:
        print(f"[cps_bench] job {job_num} ({job_dir.name}) already FINISHED: skipped", flush=True)
        jobs.write_state(job_dir, status="SKIPPED", ended=time.time(), mse=done.get("mse"))
        return float(done.get("mse", float("nan")))
    (job_dir / "error.txt").unlink(missing_ok=True)
    try:
        with sigterm_as_exit():
            row = execute(dcfg, job_dir, parent=parent)
    except ConfigError as exc:  # reached only when the precheck was bypassed
        print(f"error: {exc}", file=sys.stderr)
        jobs.write_state(job_dir, status="FAILED", ended=time.time(), error=str(exc))
        return float("nan")
    except Exception as exc:
        # one crashed job must not stop the sweep: its MLflow run is already FAILED
        return crashed(job_dir, job_num, exc)
    return float(row["mse"])


def crashed(job_dir: Path, job_num: int, exc: BaseException) -> float:
    """A crashed job's traceback in ``error.txt``, its state FAILED, one line; ``nan``."""
    (job_dir / "error.txt").write_text(traceback.format_exc())
    jobs.write_state(job_dir, status="FAILED", ended=time.time(), error=repr(exc))
    print(
        f"error: job {job_num} ({job_dir.name}) failed: {exc!r}; "
        f"traceback in {job_dir / 'error.txt'}",
        file=sys.stderr,
        flush=True,
    )
    return float("nan")


def set_job(dcfg: DictConfig, job_dir: Path, job_num: int, parent: str | None) -> float:
    """A seed set in a multirun: the seeds that FINISHED before are skipped, never fatal."""
    todo = seedset.unfinished_seeds(dcfg, job_dir, parent)
    if not todo:
        print(f"[cps_bench] job {job_num} ({job_dir.name}) already FINISHED: skipped", flush=True)
        jobs.write_state(job_dir, status="SKIPPED", ended=time.time())
        return float("nan")
    if len(todo) < len(dcfg.seeds):
        print(f"[cps_bench] job {job_num} ({job_dir.name}): running seeds {todo} "
              "(the others FINISHED before)", flush=True)  # fmt: skip
    (job_dir / "error.txt").unlink(missing_ok=True)
    try:
        with sigterm_as_exit():
            rows = seedset.execute_set(dcfg, job_dir, parent=parent, only=todo)
    except Exception as exc:
        seedset.fail_members(dcfg, job_dir, todo, repr(exc))
        return crashed(job_dir, job_num, exc)
    return min(float(r["mse"]) for r in rows)


@hydra.main(config_path=str(CONF_DIR), config_name="config", version_base="1.3")
def main(dcfg: DictConfig) -> float:
    from hydra.types import RunMode

    hc = HydraConfig.get()
    job_dir = Path(hc.runtime.output_dir)
    if hc.mode == RunMode.MULTIRUN:
        return sweep_job(dcfg, job_dir, hc.job.num, Path(hc.sweep.dir))
    try:
        with sigterm_as_exit():
            if seedset.is_set(dcfg):
                rows = seedset.execute_set(dcfg, job_dir)
                return min(float(r["mse"]) for r in rows)
            row = execute(dcfg, job_dir)
    except ConfigError as exc:  # reached only when the precheck was bypassed
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    return float(row["mse"])


def cli() -> None:
    """Check the command line (one-line errors), then hand over to Hydra.

    A multirun's exit status is set by its callback (:class:`cps_bench.sweep.SweepCallback`):
    non-zero when a job failed or the report could not be built.
    """
    from cps_bench.cli import prepare

    argv, err = prepare(sys.argv[1:])
    if err is not None:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    sys.argv = [sys.argv[0], *argv]
    main()


if __name__ == "__main__":
    cli()
