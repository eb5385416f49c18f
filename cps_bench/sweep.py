"""Hydra callback for multiruns: one MLflow parent run per sweep, the report at the end.

In the launching process, before any job starts, it creates the tracking store (so
parallel jobs never race on a fresh sqlite database's migration) and a parent run; the
jobs nest their runs under it (the id travels in an environment variable and in
``<sweep dir>/parent_run_id`` for launchers that start jobs elsewhere). At the end it
builds the report from the jobs that finished, logs it to the parent, and ends the
parent FINISHED, or FAILED when a job failed.
"""

from __future__ import annotations

import json
import os
import time
import traceback
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig

PARENT_RUN_ENV = "CPS_BENCH_PARENT_RUN_ID"
PARENT_FILE = "parent_run_id"
STATE = {"failed": False}  # read by cps_bench.run.cli to set the exit code


def job_dirs(sweep_dir: Path) -> list[Path]:
    """The job directories of a sweep (those Hydra wrote a ``.hydra`` folder into)."""
    return sorted(p.parent for p in sweep_dir.glob("*/.hydra"))


def parent_run_id(sweep_dir: Path | None) -> str | None:
    """The sweep's parent run id for a job: from the environment, else from the sweep dir."""
    rid = os.environ.get(PARENT_RUN_ENV)
    if rid:
        return rid
    if sweep_dir is not None and (sweep_dir / PARENT_FILE).is_file():
        return (sweep_dir / PARENT_FILE).read_text().strip() or None
    return None


class SweepCallback(Callback):
    """Parent MLflow run, report and exit status of a multirun (see the module docstring)."""

    def __init__(self) -> None:
        self.parent: str | None = None
        self.uri: str | None = None
        self.t0 = 0.0

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        from cps_bench import tracking

        self.t0 = time.perf_counter()
        STATE["failed"] = False
        sweep_dir = Path(str(config.hydra.sweep.dir))
        sweep_dir.mkdir(parents=True, exist_ok=True)
        if not config.tracking.enabled:
            return
        self.uri = config.tracking.uri or tracking.default_uri()
        tracking.init_store(self.uri)
        overrides = " ".join(config.hydra.overrides.task)
        name = f"sweep__{sweep_dir.parent.name}_{sweep_dir.name}"
        self.parent = tracking.start_parent(
            self.uri,
            config.tracking.experiment,
            name,
            params={"sweep_dir": str(sweep_dir), "overrides": overrides or "(none)"},
        )
        os.environ[PARENT_RUN_ENV] = self.parent
        (sweep_dir / PARENT_FILE).write_text(self.parent)
        print(f"[cps_bench] sweep parent run {self.parent} in {self.uri}", flush=True)

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        from cps_bench import tracking

        sweep_dir = Path(str(config.hydra.sweep.dir))
        jobs = job_dirs(sweep_dir)
        failed = [j for j in jobs if not (j / "eval" / "kpis.csv").is_file()]
        wall = time.perf_counter() - self.t0
        summary = summarise(jobs, wall)
        (sweep_dir / "report").mkdir(exist_ok=True)
        (sweep_dir / "report" / "sweep_summary.json").write_text(json.dumps(summary, indent=2))
        report_ok = True
        try:
            from cps_bench.report import build_report

            build_report(sweep_dir, tracking_uri=self.uri, parent_run_id=self.parent)
        except Exception:  # the sweep's results stay; say what went wrong
            report_ok = False
            traceback.print_exc()
        if self.parent is not None:
            tracking.log_to_run(
                self.uri,
                self.parent,
                metrics={
                    "sweep/wall_time_s": wall,
                    "sweep/jobs": len(jobs),
                    "sweep/failed": len(failed),
                    "sweep/tracking_overhead_s": summary["tracking_overhead_s"],
                },
            )
            status = "FINISHED" if not failed and report_ok else "FAILED"
            tracking.end_run(self.uri, self.parent, status)
        STATE["failed"] = bool(failed) or not report_ok
        print(
            f"[cps_bench] sweep done in {wall:.0f} s: {len(jobs) - len(failed)}/{len(jobs)} "
            f"jobs finished"
            + (f"; failed: {', '.join(j.name for j in failed)}" if failed else "")
            + f"; report in {sweep_dir / 'report'}",
            flush=True,
        )


def summarise(jobs: list[Path], wall: float) -> dict:
    """Per-job timings (from each job's ``timing.json``) and the sweep totals."""
    rows = []
    for j in jobs:
        t = j / "timing.json"
        rows.append(
            {"job": j.name, **(json.loads(t.read_text()) if t.is_file() else {"failed": True})}
        )
    overhead = sum(r.get("tracking_overhead_s", 0.0) for r in rows)
    return {
        "wall_time_s": wall,
        "jobs": rows,
        "tracking_overhead_s": overhead,
        "tracking_share_of_job_time": overhead
        / max(1e-9, sum(r.get("wall_time_s", 0.0) for r in rows)),
    }
