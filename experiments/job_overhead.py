"""Where a job's time goes outside training and evaluation, in a warm process.

A sweep's launcher (joblib/loky) runs all jobs in a few long-lived worker processes, so
imports and process start are paid once per worker, not per job. This script runs
``cps_bench.run.execute`` several times in one process (as a worker does) and times each
phase of the job with wrappers around the functions that do the work: tracker start
(MLflow run creation), detector calibration, training, evaluation, the CSV files, the
per-run figures, the MLflow logging calls. The first job of the process is reported
apart (it pays the imports and the store's first connection).

    python experiments/job_overhead.py --jobs 3 controller=pid algo=none
    python experiments/job_overhead.py --jobs 2 --out experiments/results/job_overhead.json \
        controller=pid algo=ddpg
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import tempfile
import time
from collections import defaultdict
from pathlib import Path

TIMES: dict[str, float] = defaultdict(float)


def timed(owner, name: str, label: str) -> None:
    """Replace ``owner.name`` by a wrapper that adds its wall time to ``TIMES[label]``."""
    fn = getattr(owner, name)

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            TIMES[label] += time.perf_counter() - t0

    setattr(owner, name, wrapper)


def instrument() -> None:
    from cps_bench import detection, evaluate, plots, run, tracking

    timed(tracking.Tracker, "__enter__", "tracker_start")
    timed(tracking.Tracker, "__exit__", "tracker_end")
    timed(tracking.Tracker, "log_artifact", "log_artifact")
    timed(tracking.Tracker, "log_artifacts", "log_artifact")
    timed(tracking.Tracker, "log_metrics", "log_metrics")
    timed(run, "train_phase", "train_phase")
    timed(run, "evaluate_phase", "evaluate_phase")
    timed(detection, "calibrate_run", "calibrate")  # imported by execute at each call
    timed(evaluate, "write_csvs", "write_csvs")
    timed(plots, "plot_run", "plot_run")
    timed(evaluate, "format_table", "format_table")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=3, help="jobs run one after the other")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args()
    t_imp = time.perf_counter()
    import torch
    from hydra import compose, initialize_config_dir

    from cps_bench import run
    from cps_bench.config import CONF_DIR

    imports_s = time.perf_counter() - t_imp
    instrument()
    tmp = Path(tempfile.mkdtemp(prefix="job_overhead_"))
    overrides = [f"tracking.uri=sqlite:///{tmp}/mlruns/mlflow.db", *args.overrides]
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        dcfg = compose("config", overrides=overrides)
    rows = []
    for i in range(args.jobs):
        TIMES.clear()
        t0 = time.perf_counter()
        run.execute(dcfg, tmp / f"job{i}")
        wall = time.perf_counter() - t0
        row = {"job": i, "wall_s": wall, **TIMES}
        inner = row.get("train_phase", 0) + row.get("evaluate_phase", 0)
        row["other_s"] = wall - inner - sum(
            row.get(k, 0) for k in ("calibrate", "write_csvs", "plot_run", "tracker_start",
                                    "tracker_end", "log_artifact", "log_metrics")
        )  # fmt: skip
        rows.append(row)
    torch.set_num_threads(1)
    keys = [k for k in rows[-1] if k != "job"]
    warm = rows[1:] or rows
    med = {k: statistics.median(r.get(k, 0.0) for r in warm) for k in keys}
    print(f"imports {imports_s:.2f} s (once per process)")
    print(f"{'phase':<16} {'first job s':>12} {'warm median s':>14}")
    for k in keys:
        print(f"{k:<16} {rows[0].get(k, 0.0):>12.3f} {med[k]:>14.3f}")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        out = {"overrides": args.overrides, "imports_s": imports_s, "jobs": rows, "warm": med}
        args.out.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
