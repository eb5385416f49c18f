"""Two sweep reports' ``kpis.csv`` compared cell by cell, the timing KPIs left out.

A change that should not alter results (speed work) is checked by running the study again
and comparing its report with the committed one (``docs/paper_sweep/kpis.csv``): every
non-timing cell (means, CIs, ranks of the error, resilience and fallback KPIs) must be the
same text. The timing KPIs (``step_time_*``, ``train_time_s``, ``train_cpu_s``,
``cpu_pct``) measure the machine and differ between any two runs.

On another CPU the same code can differ in the last bit: numpy picks its float64 ``exp``
by the CPU's instruction set (AVX-512 or AVX2), and the two round differently, so the
resilience index (the one KPI built on ``exp``) moves by about 1e-16 relative between such
machines. The output therefore also gives the largest relative difference and how many
cells differ by more than ``--rtol``; the exit code is 0 only when no cell differs by more
than ``--rtol`` (default 0: the same text).

    python experiments/compare_kpis.py docs/paper_sweep/kpis.csv multirun/paper/<date>/report/kpis.csv
    python experiments/compare_kpis.py --rtol 1e-12 a.csv b.csv   # rounding allowed
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from collections import Counter
from pathlib import Path

TIMING = ("step_time_", "train_time_s", "train_cpu_s", "cpu_pct")


def rows(path: Path) -> dict[tuple[str, str], dict[str, str]]:
    with path.open(newline="") as f:
        return {(r["scenario"], r["config"]): r for r in csv.DictReader(f)}


def relative_difference(x: str, y: str | None) -> float:
    """``|x - y| / max(|x|, |y|)`` of two cells, 0 for the same text, inf if not numbers."""
    if x == y:
        return 0.0
    try:
        fx, fy = float(x), float(y)
    except (TypeError, ValueError):
        return math.inf
    if fx == fy or (math.isnan(fx) and math.isnan(fy)):  # "1" and "1.0"; "nan" and "NaN"
        return 0.0
    if not (math.isfinite(fx) and math.isfinite(fy)):  # a NaN or inf against anything else
        return math.inf
    return abs(fx - fy) / max(abs(fx), abs(fy))


def compare(a: Path, b: Path, rtol: float = 0.0) -> dict:
    ra, rb = rows(a), rows(b)
    keys = sorted(set(ra) & set(rb))
    cols = [c for c in next(iter(ra.values())) if not c.startswith(TIMING)]
    differing = [
        {"scenario": k[0], "config": k[1], "column": c, "a": ra[k][c], "b": rb[k].get(c)}
        for k in keys
        for c in cols
        if ra[k][c] != rb[k].get(c)
    ]
    rel = [relative_difference(d["a"], d["b"]) for d in differing]
    beyond = [d for d, r in zip(differing, rel) if r > rtol]
    return {
        "a": str(a),
        "b": str(b),
        "rows_compared": len(keys),
        "rows_only_in_a": len(set(ra) - set(rb)),
        "rows_only_in_b": len(set(rb) - set(ra)),
        "columns_compared": len(cols),
        "timing_columns_left_out": [c for c in next(iter(ra.values())) if c.startswith(TIMING)],
        "cells_differing": len(differing),
        "columns_differing": dict(Counter(d["column"] for d in differing)),
        "largest_relative_difference": max(rel, default=0.0),
        "rtol": rtol,
        "cells_differing_beyond_rtol": len(beyond),
        "first_differences": (beyond or differing)[:20],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    ap.add_argument(
        "--rtol",
        type=float,
        default=0.0,
        help="relative difference a cell may have (default 0: the same text)",
    )
    args = ap.parse_args()
    if not args.rtol >= 0:
        ap.error(f"--rtol={args.rtol} is not allowed: must be >= 0")
    out = compare(args.a, args.b, args.rtol)
    print(json.dumps({k: v for k, v in out.items() if k != "timing_columns_left_out"}, indent=2))
    same = not (
        out["cells_differing_beyond_rtol"] or out["rows_only_in_a"] or out["rows_only_in_b"]
    )
    sys.exit(0 if same else 1)


if __name__ == "__main__":
    main()
