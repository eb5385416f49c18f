"""A sweep's report: the trajectory files read as numpy columns against row by row.

``python -m cps_bench.report`` reads every job's ``eval/trajectories.csv`` (the paper study:
110 files of 62,400 rows). This script builds the report of one sweep twice per repeat,
interleaved in one process: with :func:`cps_bench.report.read_trajectories` (numpy columns,
row by row only where a file needs it) and with every file read row by row
(``_trajectory_rows``, the reader before), each into its own folder, and checks that both
folders hold the same bytes in every file. Wall and CPU seconds, medians.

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


def build(sweep: Path, out: Path, rows: bool) -> tuple[float, float, float]:
    """(wall s, CPU s, s spent reading trajectories) of one report."""
    reader = report._trajectory_rows if rows else report.read_trajectories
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
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_report_"))
    times: dict[str, list[tuple[float, float, float]]] = {"columns": [], "rows": []}
    for i in range(args.repeats):
        for side in ("rows", "columns") if i % 2 else ("columns", "rows"):
            times[side].append(build(args.sweep_dir, tmp / side, rows=side == "rows"))
            w, c, r = times[side][-1]
            print(f"repeat {i} {side:<8} wall {w:6.1f} s  CPU {c:6.1f} s  reading {r:6.1f} s")
    differ = same_files(tmp / "columns", tmp / "rows")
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
        "report_speedup_wall": med["rows"]["wall_s"] / med["columns"]["wall_s"],
        "reading_speedup": med["rows"]["read_s"] / med["columns"]["read_s"],
        "files_differing": differ,
        "runs": times,
    }
    print(json.dumps({k: v for k, v in out.items() if k != "runs"}, indent=2))
    if differ:
        raise SystemExit(f"the two reports differ in {differ}")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
