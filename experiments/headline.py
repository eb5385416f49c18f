"""The headline table of a sweep report: per configuration, the mean over seeds of the
in-distribution (``all``) and held-out (``all_heldout``) MSE and ReI and ``all``'s recovery
time, with the paired verdicts of each trained configuration against its fixed start and the
strongest baseline of its kind (from ``paired.csv``).

    python experiments/headline.py multirun/paper/<stamp>/report [--rewards lya]

Prints a Markdown table (the tables of docs/results.md and docs/history.md are made with it).
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

COLUMNS = (
    ("all", "mse"),
    ("all_heldout", "mse"),
    ("all", "rei"),
    ("all_heldout", "rei"),
    ("all", "t_rec_s"),
)


def read(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


def verdicts(paired: list[dict[str, str]], config: str) -> str:
    out = []
    for row in paired:
        if row["config"] == config and row["metric"] == "all.mse":
            out.append(f"{row['comparison']}: {float(row['rel_diff_pct']):+.1f} % {row['verdict']}")
    return "; ".join(out)


def table(report: Path, rewards: set[str] | None) -> str:
    kpis = read(report / "kpis.csv")
    paired = read(report / "paired.csv") if (report / "paired.csv").is_file() else []
    rows: dict[str, dict[tuple[str, str], float]] = {}
    for row in kpis:
        cfg = row["config"]
        if rewards and row.get("algo") != "none" and row.get("reward") not in rewards:
            continue
        for scen, key in COLUMNS:
            if row["scenario"] == scen and f"{key}_mean" in row and row[f"{key}_mean"] != "":
                rows.setdefault(cfg, {})[(scen, key)] = float(row[f"{key}_mean"])
    head = "| configuration | seeds | " + " | ".join(f"{k} `{s}`" for s, k in COLUMNS)
    lines = [head + " | all.mse paired |", "|---|---:|" + "---:|" * len(COLUMNS) + "---|"]
    seeds = {r["config"]: r["n_seeds"] for r in kpis if r["scenario"] == "all"}
    for cfg, vals in rows.items():
        cells = [f"{vals[c]:.4g}" if c in vals else "" for c in COLUMNS]
        lines.append(
            f"| {cfg} | {seeds.get(cfg, '')} | "
            + " | ".join(cells)
            + f" | {verdicts(paired, cfg)} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("report", type=Path, help="a sweep's report directory")
    ap.add_argument("--rewards", default="", help="comma-separated rewards of the trained rows")
    args = ap.parse_args()
    if not (args.report / "kpis.csv").is_file():
        raise SystemExit(f"error: report={args.report} is not allowed: it has no kpis.csv")
    rewards = {r for r in args.rewards.split(",") if r} or None
    print(table(args.report, rewards))


if __name__ == "__main__":
    main()
