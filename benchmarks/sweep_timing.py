"""Where the time of a sweep goes: per-job wall, training, evaluation and tracking time.

Reads ``<sweep dir>/report/sweep_summary.json`` (written by the sweep callback) and the
jobs' ``timing.json``; prints a table and writes ``<sweep dir>/report/timing.json``.

    python benchmarks/sweep_timing.py multirun/paper/<date_time>
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweep_dir", type=Path)
    args = ap.parse_args()
    summary = json.loads((args.sweep_dir / "report" / "sweep_summary.json").read_text())
    rows = [r for r in summary["jobs"] if not r.get("failed")]
    groups: dict[str, list[dict]] = {}
    for r in rows:
        name = r["job"].split("_", 1)[1].rsplit("_s", 1)[0]  # <num>_<ctrl>_<algo>_<reward>_s<seed>
        groups.setdefault(name, []).append(r)
    print(
        f"{'configuration':<24} {'jobs':>4} {'wall s':>8} {'train s':>8} {'eval s':>7} {'track s':>8}"
    )
    for name, rs in sorted(groups.items()):
        med = {
            k: statistics.median(r[k] for r in rs)
            for k in ("wall_time_s", "train_time_s", "eval_time_s", "tracking_overhead_s")
        }
        print(
            f"{name:<24} {len(rs):>4} {med['wall_time_s']:>8.1f} {med['train_time_s']:>8.1f} "
            f"{med['eval_time_s']:>7.1f} {med['tracking_overhead_s']:>8.2f}"
        )
    total = {
        k: sum(r[k] for r in rows)
        for k in ("wall_time_s", "train_time_s", "eval_time_s", "tracking_overhead_s")
    }
    out = {
        "sweep_wall_time_s": summary["wall_time_s"],
        "jobs": len(summary["jobs"]),
        "failed": len(summary["jobs"]) - len(rows),
        "job_time_total_s": total["wall_time_s"],
        "train_time_total_s": total["train_time_s"],
        "eval_time_total_s": total["eval_time_s"],
        "tracking_time_total_s": total["tracking_overhead_s"],
        "tracking_share_of_job_time": total["tracking_overhead_s"]
        / max(total["wall_time_s"], 1e-9),
        "parallel_efficiency": total["wall_time_s"] / max(summary["wall_time_s"], 1e-9),
    }
    print(json.dumps(out, indent=2))
    (args.sweep_dir / "report" / "timing.json").write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
