"""Hydra callback for multiruns: one MLflow parent run per sweep, progress, the report.

In the launching process, before any job starts, it creates the tracking store (so
parallel jobs never race on a fresh sqlite database's migration), ends as KILLED the
runs left RUNNING on this host by dead processes, and creates a parent run — or, for a
sweep directory that already has one (a resumed sweep), opens it again. The jobs nest
their runs under it (the id travels in an environment variable and in
``<sweep dir>/parent_run_id`` for launchers that start jobs elsewhere). While the jobs
run, :class:`~cps_bench.runner.progress.SweepProgress` shows counts, ETA and the best job. At
the end it ends the sweep's orphans (runs still RUNNING, and ``job.json`` files left
RUNNING by processes that are gone) as KILLED, builds the report from the jobs that
finished, logs it to the parent, and ends the parent FINISHED, or FAILED when a job
failed; then the process exits with status 1 if anything failed, 2 if a job met a fault
(a full disk, a signal). SIGINT or SIGTERM stop the sweep: :func:`interrupted` ends it the
same way (the parent KILLED) and gives the one line the command prints.
"""

from __future__ import annotations

import atexit
import json
import os
import time
import traceback
from datetime import datetime
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from cps_bench.records import atomic

PARENT_RUN_ENV = "CPS_BENCH_PARENT_RUN_ID"
PARENT_FILE = "parent_run_id"
SWEEP_FILE = "sweep.json"
EXPERIMENT_KIND = {"mlflow.experimentKind": "custom_model_development"}  # UI: model training


def job_dirs(sweep_dir: Path) -> list[Path]:
    """The job directories of a sweep (those Hydra wrote a ``.hydra`` folder into), a seed
    set's replaced by its seed directories (one per run; :mod:`cps_bench.runner.seedset`)."""
    from cps_bench.records.jobs import expand_sets

    return expand_sets(sorted(p.parent for p in sweep_dir.glob("*/.hydra")))


def parent_run_id(sweep_dir: Path | None) -> str | None:
    """The sweep's parent run id for a job: from the environment, else from the sweep dir."""
    rid = os.environ.get(PARENT_RUN_ENV)
    if rid:
        return rid
    if sweep_dir is not None and (sweep_dir / PARENT_FILE).is_file():
        return (sweep_dir / PARENT_FILE).read_text().strip() or None
    return None


def count_jobs(config: DictConfig) -> int:
    """How many jobs the sweep launches (command line crossed with the sweeper's grids)."""
    from hydra_plugins.cps_bench_sweeper.grids import expand_grids

    sweeper = config.hydra.sweeper
    task = list(config.hydra.overrides.task)
    params = sweeper.get("params")
    params = OmegaConf.to_container(params) if OmegaConf.is_config(params) else dict(params or {})
    grids = list(sweeper.get("grids") or [])
    return len(expand_grids(task, grids or None, params))


def parallelism(config: DictConfig) -> int:
    """Jobs the launcher runs at once (for the ETA)."""
    launcher = config.hydra.launcher
    n = launcher.get("n_jobs") or launcher.get("array_parallelism") or 1
    return (os.cpu_count() or 1) if int(n) < 0 else int(n)


def parent_name(experiment: str, total: int) -> str:
    """A parent run name a person reads: experiment, date and job count."""
    return f"{experiment} sweep {datetime.now():%Y-%m-%d %H:%M} ({total} jobs)"


_ACTIVE: list[SweepCallback] = []  # the sweep this process launches (for interrupted())


def end_dead_jobs(sweep_dir: Path, wait_s: float = 0.0) -> list[str]:
    """Jobs of the sweep left RUNNING by a process that is gone (a worker the launcher
    killed) ended KILLED, after waiting up to ``wait_s`` for running ones to end on their
    own; ``[job]``. Jobs of this process (an in-process launcher) count as gone."""
    import psutil

    from cps_bench.records import jobs

    def running() -> dict[str, dict]:
        states = {**jobs.states(sweep_dir), **jobs.run_states(sweep_dir)}
        return {n: s for n, s in states.items() if s.get("status") == "RUNNING"}

    others = set()
    for st in running().values():
        pid = st.get("pid")
        if pid and pid != str(os.getpid()) and jobs.process_alive(st.get("host"), pid):
            others.add(int(pid))
    if others and wait_s > 0:
        procs = []
        for pid in others:
            try:
                procs.append(psutil.Process(pid))
            except psutil.Error:
                continue
        psutil.wait_procs(procs, timeout=wait_s)
    ended = []
    for name, st in running().items():
        pid = st.get("pid")
        ours = pid == str(os.getpid())
        if not ours and jobs.process_alive(st.get("host"), pid, st.get("pid_started")) is not False:
            continue
        reason = f"its sweep ended while it was RUNNING (host {st.get('host')}, pid {pid})"
        jobs.write_state(sweep_dir / name, status="KILLED", ended=time.time(), error=reason,
                         fault="killed")  # fmt: skip
        ended.append(name)
    return ended


def interrupted(exc: BaseException) -> str:
    """The one line of a command stopped by a signal; a sweep of this process is ended
    first (its jobs and runs KILLED, the report of what finished, the parent KILLED)."""
    from cps_bench.records.faults import signal_name

    sig = signal_name(exc)
    cb = _ACTIVE[0] if _ACTIVE else None
    if cb is None or cb.config is None:
        return f"interrupted by {sig} before any job started: nothing was written"
    if not cb._ended:
        cb.finish(cb.config, interrupted=exc)
    counts = cb.counts
    parts = [f"{counts.get(s, 0)} {s}" for s in ("FINISHED", "KILLED", "FAILED") if counts.get(s)]
    left = cb.total - sum(counts.values())
    parent = f"; its parent run {cb.parent} KILLED" if cb.parent else ""
    return (
        f"interrupted by {sig}: the sweep in {cb.sweep_dir} stopped "
        f"({', '.join([*parts, f'{left} not started'])}){parent}; "
        "continue it with the same command and sweep.resume=true"
    )


class SweepCallback(Callback):
    """Parent MLflow run, progress, report and exit status of a multirun (see the module)."""

    def __init__(self) -> None:
        self.config: DictConfig | None = None
        self.sweep_dir: Path | None = None
        self.total = 0
        self.counts: dict[str, int] = {}
        self.exit_status = 1
        self.parent: str | None = None
        self.uri: str | None = None
        self.experiment = "cps_bench"
        self.t0 = 0.0
        self.progress = None
        self._ended = False

    def __getstate__(self) -> dict:
        # launchers that pickle themselves (submitit) carry their callbacks to the jobs;
        # the progress thread stays in the launching process
        return {**self.__dict__, "progress": None}

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        from cps_bench.runner.progress import SweepProgress

        self.t0 = time.perf_counter()
        sweep_dir = Path(str(config.hydra.sweep.dir))
        sweep_dir.mkdir(parents=True, exist_ok=True)
        total = count_jobs(config)
        self.config, self.sweep_dir, self.total = config, sweep_dir, total
        _ACTIVE[:] = [self]
        if config.tracking.enabled:
            self._start_parent(config, sweep_dir, total)
        info = {
            "overrides": list(config.hydra.overrides.task),
            "parent_run_id": self.parent,
            "uri": self.uri,
            "experiment": self.experiment,
            "jobs": total,
            "started": time.time(),
        }
        atomic.write_text(sweep_dir / SWEEP_FILE, json.dumps(info, indent=2))
        self.progress = SweepProgress(
            sweep_dir, total, parallel=parallelism(config), on_update=self._log_progress
        ).start()
        atexit.register(self._abandoned, config)

    def _start_parent(self, config: DictConfig, sweep_dir: Path, total: int) -> None:
        from cps_bench.records import jobs, tracking

        self.uri = config.tracking.uri or tracking.default_uri()
        self.experiment = config.tracking.experiment
        tracking.init_store(self.uri)
        tracking.experiment_id(self.uri, self.experiment, EXPERIMENT_KIND)
        for name, reason in tracking.end_orphans(self.uri, self.experiment):
            print(f"[cps_bench] ended run {name} as KILLED: {reason}", flush=True)
        old = parent_run_id_file(sweep_dir)
        if old is not None and tracking.reopen_run(self.uri, old):
            self.parent = old
            print(f"[cps_bench] resuming sweep parent run {old} in {self.uri}", flush=True)
        else:
            self.parent = tracking.start_parent(
                self.uri,
                self.experiment,
                parent_name(self.experiment, total),
                params={
                    "sweep_dir": str(sweep_dir),
                    "overrides": " ".join(config.hydra.overrides.task) or "(none)",
                },
                tags={**jobs.process_identity(), "jobs": str(total)},
            )
            print(f"[cps_bench] sweep parent run {self.parent} in {self.uri}", flush=True)
        os.environ[PARENT_RUN_ENV] = self.parent
        atomic.write_text(sweep_dir / PARENT_FILE, self.parent)

    def _log_progress(self, snap) -> None:
        from cps_bench.records import tracking

        if self.parent is not None:
            tracking.log_to_run(self.uri, self.parent, metrics=snap.metrics(), step=snap.ended)

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        if not self.finish(config):
            raise SystemExit(self.exit_status)

    def _abandoned(self, config: DictConfig) -> None:
        """At exit after the launcher itself failed (e.g. a worker was SIGKILLed)."""
        if not self._ended:
            print("[cps_bench] the launcher stopped before the sweep's end", flush=True)
            self.finish(config)

    def finish(self, config: DictConfig, interrupted: BaseException | None = None) -> bool:
        """End the sweep: orphans, report, parent status, summary line; True if all went well.

        ``interrupted``: the signal that stopped it (the parent then ends KILLED).
        """
        from cps_bench.records import jobs, tracking

        self._ended = True
        if self.progress is not None:
            self.progress.stop()
        sweep_dir = Path(str(config.hydra.sweep.dir))
        for name in end_dead_jobs(sweep_dir, wait_s=10.0 if interrupted else 0.0):
            print(f"[cps_bench] job {name} left RUNNING by a process that is gone: KILLED")
        jobs_ = job_dirs(sweep_dir)
        states = [jobs.read_state(j) or {} for j in jobs_]
        self.counts = {}
        for st in states:
            status = "FINISHED" if st.get("status") in jobs.DONE else st.get("status", "FAILED")
            self.counts[status] = self.counts.get(status, 0) + 1
        faulted = interrupted is not None or any(st.get("fault") for st in states)
        self.exit_status = 2 if faulted else 1
        failed = [j for j in jobs_ if not (j / "eval" / "kpis.csv").is_file()]
        wall = time.perf_counter() - self.t0
        summary = summarise(jobs_, wall, sweep_dir)
        atomic.write_text(
            sweep_dir / "report" / "sweep_summary.json", json.dumps(summary, indent=2)
        )
        reachable = self.parent is not None and tracking.check_uri(self.uri) is None
        report_ok = True
        try:
            from cps_bench.report.build import build_report

            if reachable:
                res = build_report(sweep_dir, tracking_uri=self.uri, parent_run_id=self.parent)
            else:
                res = build_report(sweep_dir)
            if res.missing:
                report_ok = False
                print(f"[cps_bench] {res.missing_line()}", flush=True)
        except Exception:  # the sweep's results stay; say what went wrong
            report_ok = False
            traceback.print_exc()
        ok = not failed and report_ok and interrupted is None
        if self.parent is not None and not reachable:
            print(
                f"[cps_bench] tracking store {self.uri} unreachable at the end of the sweep: "
                f"not logged: the report, the parent's end status; files kept in {sweep_dir}; "
                f"log them with: cps-bench sync {sweep_dir}",
                flush=True,
            )
            ok = False
        elif self.parent is not None:
            end = "KILLED" if interrupted is not None else None
            ok = self._end_parent(summary, len(jobs_), len(failed), ok, end) and ok
        print(
            f"[cps_bench] sweep done in {wall:.0f} s: {len(jobs_) - len(failed)}/{len(jobs_)} "
            f"jobs finished"
            + (f"; failed: {', '.join(_rel(j, sweep_dir) for j in failed)}" if failed else "")
            + f"; report in {sweep_dir / 'report'}",
            flush=True,
        )
        return ok

    def _end_parent(
        self, summary: dict, n_jobs: int, n_failed: int, ok: bool, status: str | None = None
    ) -> bool:
        from cps_bench.records import tracking

        try:
            for name, reason in tracking.end_orphans(self.uri, self.experiment, self.parent):
                print(f"[cps_bench] ended run {name} as KILLED: {reason}", flush=True)
            metrics = {
                "sweep/wall_time_s": summary["wall_time_s"],
                "sweep/jobs": n_jobs,
                "sweep/failed": n_failed,
                "sweep/tracking_overhead_s": summary["tracking_overhead_s"],
            }
            tracking.log_to_run(self.uri, self.parent, metrics=metrics)
            tracking.end_run(self.uri, self.parent, status or ("FINISHED" if ok else "FAILED"))
        except Exception as exc:
            if not tracking.is_outage(exc):
                raise
            print(
                f"[cps_bench] tracking store {self.uri} unreachable at the end of the sweep: "
                f"the parent run stays open; cps-bench sync <sweep dir> ends it",
                flush=True,
            )
            return False
        return True


def _rel(job_dir: Path, sweep_dir: Path) -> str:
    """A job dir as the sweep names it: ``3_pid_ppo_lya_s0-4/seed_2`` for a set's seed."""
    return str(job_dir.relative_to(sweep_dir)) if sweep_dir in job_dir.parents else job_dir.name


def parent_run_id_file(sweep_dir: Path) -> str | None:
    """The parent run id recorded in a sweep directory (a resumed sweep), or None."""
    path = sweep_dir / PARENT_FILE
    return (path.read_text().strip() or None) if path.is_file() else None


def summarise(jobs: list[Path], wall: float, sweep_dir: Path | None = None) -> dict:
    """Per-job timings (from each job's ``timing.json``) and the sweep totals."""
    rows = []
    for j in jobs:
        t = j / "timing.json"
        rows.append(
            {
                "job": _rel(j, sweep_dir) if sweep_dir else j.name,
                **(json.loads(t.read_text()) if t.is_file() else {"failed": True}),
            }
        )
    overhead = sum(r.get("tracking_overhead_s", 0.0) for r in rows)
    return {
        "wall_time_s": wall,
        "jobs": rows,
        "tracking_overhead_s": overhead,
        "tracking_share_of_job_time": overhead
        / max(1e-9, sum(r.get("wall_time_s", 0.0) for r in rows)),
    }
