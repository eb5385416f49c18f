"""The optimality gap: every configuration against the oracle, per scenario.

The oracle (``controller=mpc controller.oracle=true algo=none``, label ``mpc_oracle/none``;
:mod:`cps_bench.controllers.oracle`) sees the true output and plant model and no attack
reaches its loop. It shares each seed's evaluation draws (plants, channel, attack windows)
with every other configuration, so ``MSE(config) - MSE(oracle)`` on one seed is a paired
difference; its mean over the seeds both have and the 95 % percentile-bootstrap CI of that
mean are the *gap*, per scenario (``all``, ``all_heldout`` and each scenario). The ratio
is ``mean MSE(config) / mean MSE(oracle)`` on the paired seeds.

Pure functions on the report's configurations, as :mod:`cps_bench.report.paired`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

from cps_bench.records.csv_table import write_rows
from cps_bench.report.paired import by_seed, paired_diff
from cps_bench.report.stats import BOOT_SEED, CI_LEVEL, N_BOOT, sig3

ORACLE_LABEL = "mpc_oracle/none"
GAP_KPI = "mse"
GAP_COLUMNS = (
    "config",
    "scenario",
    "kpi",
    "n_seeds",
    "seeds",
    "config_mean",
    "oracle_mean",
    "gap_mean",
    "gap_lo",
    "gap_hi",
    "ratio",
)
"""Columns of ``oracle_gap.csv``, one row per (configuration, scenario)."""


def gap_rows(
    configs: Sequence, scenarios: Sequence[str], n_boot: int = N_BOOT, seed: int = BOOT_SEED
) -> list[dict]:
    """The gap of every configuration but the oracle, per scenario; ``[]`` without an oracle."""
    oracle = next((c for c in configs if c.label == ORACLE_LABEL), None)
    if oracle is None:
        return []
    rows = []
    for c in configs:
        if c.label == ORACLE_LABEL:
            continue
        for sc in scenarios:
            d = paired_diff(by_seed(c, sc, GAP_KPI), by_seed(oracle, sc, GAP_KPI), n_boot, seed)
            if d.n == 0:
                continue
            ratio = d.config_mean / d.reference_mean if d.reference_mean > 0 else math.nan
            rows.append(
                {
                    "config": c.label,
                    "scenario": sc,
                    "kpi": GAP_KPI,
                    "n_seeds": d.n,
                    "seeds": ";".join(str(s) for s in d.seeds),
                    "config_mean": d.config_mean,
                    "oracle_mean": d.reference_mean,
                    "gap_mean": d.mean,
                    "gap_lo": d.lo,
                    "gap_hi": d.hi,
                    "ratio": ratio,
                }
            )
    return rows


def gap_md(rows: Sequence[dict], n_boot: int = N_BOOT) -> list[str]:
    """The kpis.md section: one line per configuration, one column per scenario."""
    lines = ["## Gap to the oracle (MSE, paired over seeds)", ""]
    if not rows:
        return lines + [f"No oracle (`{ORACLE_LABEL}`) in the sweep.", ""]
    lines.append(
        "Gap = MSE(configuration) − MSE(oracle) per seed (same seed, same evaluation draws), "
        f"mean over the paired seeds [{CI_LEVEL:.0%} percentile-bootstrap CI, {n_boot} "
        "resamples] and, in parentheses, the ratio of the mean MSEs. The oracle is the MPC "
        "with the true output and plant model, no attack on its loop "
        "(docs/observations.md). Every number in `oracle_gap.csv`."
    )
    lines.append("")
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    cells: dict[str, dict[str, dict]] = {}
    for r in rows:
        cells.setdefault(r["config"], {})[r["scenario"]] = r
    header = ["configuration", "seeds", *scenarios]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for config, by_sc in cells.items():
        n = max(r["n_seeds"] for r in by_sc.values())
        row = [f"`{config}`", str(n)]
        for sc in scenarios:
            r = by_sc.get(sc)
            if r is None:
                row.append("—")
                continue
            ci = f" [{sig3(r['gap_lo'], sign=True)}, {sig3(r['gap_hi'], sign=True)}]"
            row.append(
                f"{sig3(r['gap_mean'], sign=True)}{ci if r['n_seeds'] > 1 else ''} "
                f"(×{sig3(r['ratio'])})"
            )
        lines.append("| " + " | ".join(row) + " |")
    return lines + [""]


def write(
    out: Path, configs: Sequence, scenarios: Sequence[str], n_boot: int, seed: int
) -> tuple[list[Path], list[str]]:
    """``oracle_gap.csv`` (when the sweep has an oracle) and the kpis.md section."""
    rows = gap_rows(configs, scenarios, n_boot, seed)
    files = [write_rows(out / "oracle_gap.csv", GAP_COLUMNS, rows)] if rows else []
    return files, gap_md(rows, n_boot)
