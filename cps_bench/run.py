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
import os
import signal
import sys
import threading
import time
import traceback
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from cps_bench.config import CONF_DIR, Config, ConfigError, to_object
from cps_bench.envs.draws import seed_everything

CRASH_ENV = "CPS_BENCH_CRASH_JOB"  # testing aid: a job whose number matches raises


def _quiet() -> bool:
    return os.environ.get("CPS_BENCH_QUIET") == "1"


def say(msg: str) -> None:
    if not _quiet():
        print(msg, flush=True)


def run_name(cfg: Config) -> str:
    return f"{cfg.controller.name}__{cfg.algo.name}__{cfg.reward.name}__s{cfg.seed}"


def write_curves(curves: dict[str, list[tuple[int, float]]], path: Path) -> Path:
    """Training curves as ``frames,name,value`` rows (read by the sweep report)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w") as f:
        f.write("frames,name,value\n")
        for name, points in curves.items():
            for frames, value in points:
                f.write(f"{int(frames)},{name},{float(value)!r}\n")
    return path


def execute(
    dcfg: DictConfig, job_dir: Path, *, parent: str | None = None, job_num: int | None = None
) -> dict:
    """Run one job into ``job_dir``; return the ``all`` KPI row."""
    from cps_bench import tracking
    from cps_bench.detection import calibrate_run
    from cps_bench.evaluate import evaluate, format_table, write_csvs
    from cps_bench.monitor import CPUMonitor
    from cps_bench.plots import plot_run

    cfg = to_object(dcfg)
    torch.set_num_threads(cfg.threads)
    seed_everything(cfg.seed)
    name = run_name(cfg)
    uri = cfg.tracking.uri or tracking.default_uri()
    params = tracking.flatten(OmegaConf.to_container(dcfg, resolve=True))
    tags = {
        "controller": cfg.controller.name,
        "algo": cfg.algo.name,
        "reward": cfg.reward.name,
        "seed": str(cfg.seed),
        "job_dir": str(job_dir),
        "pid": str(os.getpid()),
    }
    say(f"[cps_bench] {name} -> {job_dir}")
    with tracking.Tracker(
        uri,
        cfg.tracking.experiment,
        name,
        params=params,
        tags=tags,
        parent_run_id=parent,
        enabled=cfg.tracking.enabled,
    ) as tr:
        t_job = time.perf_counter()
        cfg = calibrate_run(cfg, job_dir, tr, say)  # detector threshold (no-op without one)
        policy = norm_state = None
        train_time_s, cpu_pct = 0.0, float("nan")
        if cfg.algo.name != "none":
            from cps_bench.agents import train

            say(f"[cps_bench] training {cfg.algo.name} for {cfg.train.total_frames} frames")
            result = train(cfg, job_dir=job_dir, tracker=tr)
            policy, norm_state = result.policy, result.norm_state
            train_time_s, cpu_pct = result.train_time_s, result.cpu_pct
            tr.log_artifact(result.policy_path)
            tr.log_artifact(write_curves(result.curves, job_dir / "train" / "curves.csv"), "train")
        if job_num is not None and os.environ.get(CRASH_ENV) == str(job_num):
            raise RuntimeError(f"forced crash of job {job_num} ({CRASH_ENV})")
        t_eval = time.perf_counter()
        say(
            f"[cps_bench] evaluating on {', '.join(cfg.eval.scenarios)} "
            f"({cfg.eval.episodes} episodes each)"
        )
        with CPUMonitor() as mon:
            ev = evaluate(
                cfg,
                policy=policy,
                norm_state=norm_state,
                train_time_s=train_time_s,
                cpu_pct=cpu_pct,
                progress=say,
            )
        if cfg.algo.name == "none":  # no training phase: cpu_pct of the evaluation (SPEC §9)
            for row in ev.rows:
                row["cpu_pct"] = mon.mean_pct
        eval_dir = job_dir / "eval"
        traj_path, kpi_path = write_csvs(ev, eval_dir)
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
        eval_s = time.perf_counter() - t_eval
        tr.log_metrics(
            {
                "job/wall_time_s": time.perf_counter() - t_job,
                "job/eval_time_s": eval_s,
                "job/tracking_overhead_s": tr.overhead_s,
            }
        )
        tr.log_artifact(traj_path, "eval")
        tr.log_artifact(kpi_path, "eval")
        for fig in figures:
            tr.log_artifact(fig, "plots")
        hydra_dir = job_dir / ".hydra"
        if hydra_dir.is_dir():
            tr.log_artifacts(hydra_dir, "config")
        if tr.run_id:
            say(f"[cps_bench] MLflow run {tr.run_id} in {uri}")
    timing = {
        "wall_time_s": time.perf_counter() - t_job,
        "train_time_s": train_time_s,
        "eval_time_s": eval_s,
        "tracking_overhead_s": tr.overhead_s,
    }
    (job_dir / "timing.json").write_text(json.dumps(timing, indent=2))
    return ev.rows[-1]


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


@hydra.main(config_path=str(CONF_DIR), config_name="config", version_base="1.3")
def main(dcfg: DictConfig) -> float:
    from hydra.types import RunMode

    from cps_bench.sweep import parent_run_id

    hc = HydraConfig.get()
    job_dir = Path(hc.runtime.output_dir)
    multirun = hc.mode == RunMode.MULTIRUN
    parent = parent_run_id(Path(hc.sweep.dir)) if multirun else None
    try:
        with sigterm_as_exit():
            row = execute(dcfg, job_dir, parent=parent, job_num=hc.job.num if multirun else None)
    except ConfigError as exc:  # reached only when the precheck was bypassed
        print(f"error: {exc}", file=sys.stderr)
        if multirun:
            return float("nan")
        sys.exit(2)
    except Exception as exc:
        if not multirun:
            raise
        # one crashed job must not stop the sweep: its MLflow run is already FAILED
        (job_dir / "error.txt").write_text(traceback.format_exc())
        print(
            f"error: job {hc.job.num} ({job_dir.name}) failed: {exc!r}; "
            f"traceback in {job_dir / 'error.txt'}",
            file=sys.stderr,
            flush=True,
        )
        return float("nan")
    return float(row["mse"])


def cli() -> None:
    """Check the command line (one-line errors), then hand over to Hydra."""
    from cps_bench.cli import precheck
    from cps_bench.sweep import STATE

    err = precheck(sys.argv[1:])
    if err is not None:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    main()
    if STATE["failed"]:
        sys.exit(1)


if __name__ == "__main__":
    cli()
