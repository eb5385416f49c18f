"""Entry point: ``python -m cps_bench.run [overrides]`` (a Hydra app, ``conf/config.yaml``).

validate → storage → seed → build → (train) → evaluate → KPIs (MLflow, ``eval/kpis.csv``)
→ ``eval/trajectories.csv`` → plots → track.

Faults end in one line and exit status 2, every file written so far kept, nothing left
RUNNING (docs/faults.md): a full disk, an unreadable checkpoint, SIGINT or SIGTERM (the job
and its MLflow run end KILLED). A job directory found RUNNING by a process that is gone
has that run ended KILLED first; ``train.resume=true`` continues it.

Examples:
    python -m cps_bench.run controller=mpc algo=none
    python -m cps_bench.run controller=pid algo=ppo reward=lya
    python -m cps_bench.run -m algo=ppo,ddpg reward=exp,pro,lya,lin
"""

from __future__ import annotations

import contextlib
import json
import sys
import time
import traceback
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from cps_bench.config.schema import CONF_DIR, Config, ConfigError, register_configs, to_object
from cps_bench.envs.draws import seed_everything
from cps_bench.records import atomic, faults, jobs
from cps_bench.runner import seedset
from cps_bench.runner.job_steps import (
    Trained,
    check_storage,
    finish_state,
    finished_before,
    job_tags,
    log_results,
    run_name,
    say,
    tracking_uri,
    write_curves,
)


def train_phase(cfg: Config, job_dir: Path, tr) -> Trained:
    """Train the agent of ``cfg.algo`` (no-op for ``algo=none``); log policy and curves."""
    if cfg.algo.name == "none":
        return Trained()
    from cps_bench.agents.training import train
    from cps_bench.records.monitor import CPUMonitor

    say(f"[cps_bench] training {cfg.algo.name} for {cfg.train.total_frames} frames")
    with CPUMonitor(interval=1.0) as mon:
        result = train(cfg, job_dir=job_dir, tracker=tr)
    if result.resumed_from is not None:
        tr.set_tags({"cps_bench.resumed_from_frame": result.resumed_from})
    tr.log_artifact(result.policy_path)
    tr.log_artifact(write_curves(result.curves, job_dir / "train" / "curves.csv"), "train")
    cpu_s = mon.cpu_s + result.prior_cpu_s  # with the segments before a kill
    return Trained(result.policy, result.norm_state, result.train_time_s, result.cpu_pct, cpu_s)


def evaluate_phase(cfg: Config, trained: Trained):
    """The evaluation suite on the trained (or configured) controller."""
    from cps_bench.evaluation.evaluate import evaluate
    from cps_bench.records.monitor import CPUMonitor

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


def check_resume(cfg: Config, job_dir: Path) -> None:
    """With ``train.resume=true``, the checkpoint is read before any state or run is written:
    an unreadable one stops the job with one line (:class:`CheckpointError`)."""
    if not cfg.train.resume or cfg.algo.name == "none":
        return
    from cps_bench.agents.loop import CHECKPOINT, read_checkpoint

    read_checkpoint(job_dir / CHECKPOINT, cfg, [cfg.seed], warn=False)  # a set of one seed


def start_job(cfg: Config, job_dir: Path, key: str) -> str | None:
    """What a job checks before its work: storage, a RUNNING state of a dead process (ended
    KILLED, :func:`cps_bench.records.jobs.take_over`), the checkpoint to resume from. Returns the
    MLflow run to continue (``train.resume=true`` after a kill), or None."""
    check_storage(cfg, job_dir, key)
    uri = tracking_uri(cfg)
    rid = jobs.take_over(job_dir, uri if cfg.tracking.enabled else None, key, say)
    check_resume(cfg, job_dir)
    return rid if cfg.train.resume and cfg.tracking.enabled else None


def execute(
    dcfg: DictConfig, job_dir: Path, *, parent: str | None = None, key: str | None = None
) -> dict:
    """Run one job into ``job_dir``; return the ``all`` KPI row.

    ``<job_dir>/job.json`` follows the job (RUNNING, then FINISHED with its numbers);
    a job whose tracking store went away finishes all the same and lists in it what was
    not logged (``cps-bench sync`` logs it later). Before any work it checks
    :func:`start_job` (``key``: the setting naming the job's folder, for its errors;
    default ``hydra.run.dir=<job_dir>``).
    """
    from cps_bench.evaluation.detection import calibrate_run
    from cps_bench.records import tracking

    cfg = to_object(dcfg)
    resume_run = start_job(cfg, job_dir, key or f"hydra.run.dir={job_dir}")
    torch.set_num_threads(cfg.threads)
    seed_everything(cfg.seed)
    name = run_name(cfg)
    uri = tracking_uri(cfg)
    chash = jobs.config_hash(dcfg)
    t_job = time.perf_counter()
    jobs.write_state(job_dir, status="RUNNING", name=name, config_hash=chash, started=time.time(),
                     uri=uri, experiment=cfg.tracking.experiment, parent_run_id=parent,
                     **jobs.process_identity(), **jobs.CLEARED)  # fmt: skip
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
        resume_run_id=resume_run,
    ) as tr:
        jobs.write_state(job_dir, run_id=tr.run_id)
        if tr.resumed:
            say(f"[cps_bench] continuing MLflow run {tr.run_id} (train.resume=true)")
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
    atomic.write_text(job_dir / "timing.json", json.dumps(timing, indent=2))
    finish_state(job_dir, tr, ev.all_row, timing["wall_time_s"])
    return ev.all_row


def sigterm_as_exit():
    """SIGINT and SIGTERM (a launcher's timeout, ``kill``, Ctrl-C) raise
    :class:`~cps_bench.records.faults.Interrupted` while a job runs: its tracker ends the MLflow run
    KILLED, the job's state becomes KILLED (:func:`stop_job`)."""
    return faults.signals_raise()


def stop_job(
    job_dir: Path, exc: BaseException, members: list[Path] | None = None
) -> tuple[str, bool]:
    """A job stopped by ``exc``: its state (and its seeds', ``members``) ended, KILLED for a
    signal, FAILED otherwise; returns its one line and whether ``exc`` is a fault (a signal,
    a full disk, bad input: exit status 2) rather than a crash (a traceback in
    ``error.txt``)."""
    state = jobs.read_state(job_dir) or {}
    what = state.get("name") or job_dir.name
    rid = state.get("run_id")
    fields: dict = {"ended": time.time()}
    if faults.is_interrupt(exc):
        sig = faults.signal_name(exc)
        status, fault = "KILLED", True
        fields.update(fault="interrupted", error=f"interrupted by {sig}")
        line = (
            f"interrupted by {sig}: {what} stopped, its job.json"
            + (f" and MLflow run {rid}" if rid else "")
            + " marked KILLED"
        )
    elif isinstance(exc, ConfigError | faults.Fault):
        status, fault, line = "FAILED", True, str(exc)
        fields.update(fault="input", error=line)
    elif (err := faults.storage_error(exc)) is not None:
        status, fault = "FAILED", True
        fields.update(fault="storage", error=faults.describe(err))
        line = f"{faults.describe(err, job_dir)}: {what} stopped, marked FAILED"
        if state.get("kpis_logged") and rid:
            line += f"; its KPIs are in MLflow run {rid}"
    else:
        status, fault = "FAILED", False
        with contextlib.suppress(OSError):
            atomic.write_text(job_dir / "error.txt", "".join(traceback.format_exception(exc)))
        fields.update(error=repr(exc))
        line = f"{what} failed: {exc!r}; traceback in {job_dir / 'error.txt'}"
    with contextlib.suppress(OSError):
        for d in [job_dir, *(members or [])]:
            jobs.end_own(d, status, **fields)
    if fault and not isinstance(exc, ConfigError | faults.Fault):
        kept = faults.kept(job_dir) if not members else [f"{len(members)} seed folders"]
        line += f"; kept in {job_dir}: {', '.join(kept) or 'nothing'}"
    return line, fault


def sweep_job(dcfg: DictConfig, job_dir: Path, job_num: int, sweep_dir: Path) -> float:
    """One job of a multirun: skipped when it already FINISHED, never fatal to the sweep but
    for a signal, which stops the sweep (the job KILLED, :func:`cli` says the rest)."""
    from cps_bench.runner.sweep import parent_run_id

    parent = parent_run_id(sweep_dir)
    if seedset.is_set(dcfg):
        return set_job(dcfg, job_dir, job_num, parent, sweep_dir)
    done = finished_before(dcfg, job_dir, parent)
    if done is not None:
        print(f"[cps_bench] job {job_num} ({job_dir.name}) already FINISHED: skipped", flush=True)
        jobs.write_state(job_dir, status="SKIPPED", ended=time.time(), mse=done.get("mse"))
        return float(done.get("mse", float("nan")))
    (job_dir / "error.txt").unlink(missing_ok=True)
    try:
        with sigterm_as_exit():
            row = execute(dcfg, job_dir, parent=parent, key=f"hydra.sweep.dir={sweep_dir}")
    except SystemExit:
        raise
    except BaseException as exc:
        return crashed(job_dir, job_num, exc)
    return float(row["mse"])


def crashed(job_dir: Path, job_num: int, exc: BaseException, members=None) -> float:
    """A sweep job stopped by ``exc``: its state ended (:func:`stop_job`), one line; ``nan``.

    A crash leaves its traceback in ``error.txt``; one crashed job must not stop the sweep
    (its MLflow run is already FAILED). A signal stops the sweep: re-raised.
    """
    line, _ = stop_job(job_dir, exc, members)
    if faults.is_interrupt(exc):
        say(f"[cps_bench] job {job_num} ({job_dir.name}): {line}")
        raise exc
    print(f"error: job {job_num} ({job_dir.name}): {line}", file=sys.stderr, flush=True)
    return float("nan")


def set_job(
    dcfg: DictConfig, job_dir: Path, job_num: int, parent: str | None, sweep_dir: Path | None = None
) -> float:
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
            rows = seedset.execute_set(
                dcfg,
                job_dir,
                parent=parent,
                only=todo,
                key=f"hydra.sweep.dir={sweep_dir or job_dir.parent}",
            )
    except SystemExit:
        raise
    except BaseException as exc:
        members = [job_dir / seedset.MEMBER_DIR.format(int(s)) for s in todo]
        return crashed(job_dir, job_num, exc, members)
    return min(float(r["mse"]) for r in rows)


def single_job(dcfg: DictConfig, job_dir: Path) -> float:
    """A single run (a job or a seed set): a fault ends it in one line, exit status 2; a
    crash leaves its state FAILED and its traceback to Hydra (exit status 1)."""
    members = None
    try:
        with sigterm_as_exit():
            if seedset.is_set(dcfg):
                members = [job_dir / seedset.MEMBER_DIR.format(int(s)) for s in dcfg.seeds]
                rows = seedset.execute_set(dcfg, job_dir)
                return min(float(r["mse"]) for r in rows)
            row = execute(dcfg, job_dir)
    except SystemExit:
        raise
    except BaseException as exc:
        line, fault = stop_job(job_dir, exc, members)
        if not fault:
            raise
        if faults.is_interrupt(exc) and dcfg.algo.name != "none":
            line += "; continue it with train.resume=true"
        print(f"error: {line}", file=sys.stderr, flush=True)
        sys.exit(faults.EXIT_FAULT)
    return float(row["mse"])


@hydra.main(config_path=str(CONF_DIR), config_name="config", version_base="1.3")
def main(dcfg: DictConfig) -> float:
    from hydra.types import RunMode

    hc = HydraConfig.get()
    job_dir = Path(hc.runtime.output_dir)
    if hc.mode == RunMode.MULTIRUN:
        return sweep_job(dcfg, job_dir, hc.job.num, Path(hc.sweep.dir))
    return single_job(dcfg, job_dir)


def cli() -> None:
    """Check the command line (one-line errors), then hand over to Hydra.

    A multirun's exit status is set by its callback (:class:`cps_bench.runner.sweep.SweepCallback`):
    non-zero when a job failed or the report could not be built, 2 for a fault. SIGINT and
    SIGTERM end the command in one line, exit status 2 (:func:`cps_bench.runner.sweep.interrupted`
    ends a sweep's runs).
    """
    from cps_bench.runner.cli import prepare

    register_configs()  # the registered components' options, before Hydra composes
    with faults.signals_raise():
        try:
            argv, err = prepare(sys.argv[1:])
            if err is not None:
                print(f"error: {err}", file=sys.stderr)
                sys.exit(faults.EXIT_FAULT)
            sys.argv = [sys.argv[0], *argv]
            main()
        except SystemExit:
            raise
        except BaseException as exc:
            if not faults.is_interrupt(exc):
                raise
            from cps_bench.runner.sweep import interrupted

            print(f"error: {interrupted(exc)}", file=sys.stderr, flush=True)
            sys.exit(faults.EXIT_FAULT)


if __name__ == "__main__":
    cli()
