"""Two sweep reports' ``kpis.csv`` compared cell by cell, the timing KPIs left out.

A change that should not alter results (speed work) is checked by running the study again
and comparing its report with the committed one (``docs/paper_sweep/kpis.csv``): every
non-timing cell (means, CIs, ranks of the error, resilience and fallback KPIs) must be the
same text. The timing KPIs (``step_time_*``, ``train_time_s``, ``train_cpu_s``,
``cpu_pct``) measure the machine and differ between any two runs.

    python experiments/compare_kpis.py docs/paper_sweep/kpis.csv multirun/paper/<date>/report/kpis.csv
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

TIMING = ("step_time_", "train_time_s", "train_cpu_s", "cpu_pct")


def rows(path: Path) -> dict[tuple[str, str], dict[str, str]]:
    with path.open(newline="") as f:
        return {(r["scenario"], r["config"]): r for r in csv.DictReader(f)}


def compare(a: Path, b: Path) -> dict:
    ra, rb = rows(a), rows(b)
    keys = sorted(set(ra) & set(rb))
    cols = [c for c in next(iter(ra.values())) if not c.startswith(TIMING)]
    differing = [
        {"scenario": k[0], "config": k[1], "column": c, "a": ra[k][c], "b": rb[k].get(c)}
        for k in keys
        for c in cols
        if ra[k][c] != rb[k].get(c)
    ]
    return {
        "a": str(a),
        "b": str(b),
        "rows_compared": len(keys),
        "rows_only_in_a": len(set(ra) - set(rb)),
        "rows_only_in_b": len(set(rb) - set(ra)),
        "columns_compared": len(cols),
        "timing_columns_left_out": [c for c in next(iter(ra.values())) if c.startswith(TIMING)],
        "cells_differing": len(differing),
        "first_differences": differing[:20],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    args = ap.parse_args()
    out = compare(args.a, args.b)
    print(json.dumps({k: v for k, v in out.items() if k != "timing_columns_left_out"}, indent=2))
    same = not out["cells_differing"] and not out["rows_only_in_a"] and not out["rows_only_in_b"]
    sys.exit(0 if same else 1)


if __name__ == "__main__":
    main()
