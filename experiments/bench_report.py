"""A sweep's report: the trajectories taken from the jobs' summaries, parsed as numpy
columns, and parsed row by row.

``python -m cps_bench.report`` reads what it needs of every job's ``eval/trajectories.csv``
(the paper study: 110 files of 62,400 rows). This script builds the report of one sweep once
per side and repeat, interleaved in one process, each side into its own folder:

* ``summary``: :func:`cps_bench.report.read_trajectories`, what the report does: the job's
  ``trajectories.summary.npz`` where it matches the file (:mod:`cps_bench.traj_summary`),
  else the file parsed;
* ``columns``: every file parsed (:func:`cps_bench.report.parse_trajectories`: numpy columns,
  row by row only where a file needs it), the reader before the summaries;
* ``rows``: every file read row by row (``_trajectory_rows``), the reader before that;

and checks that all folders hold the same bytes in every file. Wall and CPU seconds,
medians. On a sweep run before the jobs wrote summaries ``summary`` parses the files too.

    python experiments/bench_report.py multirun/paper/<date_time> --repeats 2 \\
        --out experiments/results/bench_report.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

from cps_bench import report

READERS = {
    "summary": report.read_trajectories,
    "columns": report.parse_trajectories,
    "rows": report._trajectory_rows,
}


def build(sweep: Path, out: Path, side: str) -> tuple[float, float, float]:
    """(wall s, CPU s, s spent reading trajectories) of one report."""
    reader = READERS[side]
    spent = [0.0]

    def timed(path):
        t = time.perf_counter()
        try:
            return reader(path)
        finally:
            spent[0] += time.perf_counter() - t

    report.read_trajectories, keep = timed, report.read_trajectories
    try:
        w, c = time.perf_counter(), time.process_time()
        report.build_report(sweep, out)
        return time.perf_counter() - w, time.process_time() - c, spent[0]
    finally:
        report.read_trajectories = keep


def same_files(a: Path, b: Path) -> list[str]:
    """Names of the files that differ (or exist on one side only)."""
    names = {p.name for p in a.iterdir()} | {p.name for p in b.iterdir()}
    return sorted(
        n
        for n in names
        if not ((a / n).is_file() and (b / n).is_file())
        or (a / n).read_bytes() != (b / n).read_bytes()
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweep_dir", type=Path)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--sides", default="summary,columns,rows", help="of " + ",".join(READERS))
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    sides = args.sides.split(",")
    if len(sides) < 2 or any(s not in READERS for s in sides):
        ap.error(f"--sides: two or more of {', '.join(READERS)}, got {args.sides!r}")
    tmp = Path(tempfile.mkdtemp(prefix="bench_report_"))
    times: dict[str, list[tuple[float, float, float]]] = {s: [] for s in sides}
    for i in range(args.repeats):
        for side in sides[::-1] if i % 2 else sides:
            times[side].append(build(args.sweep_dir, tmp / side, side))
            w, c, r = times[side][-1]
            print(f"repeat {i} {side:<8} wall {w:6.1f} s  CPU {c:6.1f} s  reading {r:6.1f} s")
    differ = sorted({n for s in sides[1:] for n in same_files(tmp / sides[0], tmp / s)})
    med = {
        side: {
            k: statistics.median(t[j] for t in ts)
            for j, k in enumerate(("wall_s", "cpu_s", "read_s"))
        }
        for side, ts in times.items()
    }
    out = {
        "sweep_dir": str(args.sweep_dir),
        "jobs_read": len(report.find_job_dirs(args.sweep_dir)),
        "repeats": args.repeats,
        "median": med,
        # each side's speed-up over the last one given (default: row by row)
        "report_speedup_wall": {s: med[sides[-1]]["wall_s"] / med[s]["wall_s"] for s in sides},
        "reading_speedup": {s: med[sides[-1]]["read_s"] / med[s]["read_s"] for s in sides},
        "files_differing": differ,
        "runs": times,
    }
    print(json.dumps({k: v for k, v in out.items() if k != "runs"}, indent=2))
    if differ:
        raise SystemExit(f"the reports differ in {differ}")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
