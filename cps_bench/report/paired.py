"""Paired statistics of a sweep: does learning help?

Every trained configuration ``controller/algo/reward`` is compared, seed by seed, with

* its **fixed start**: the same controller with ``algo=none`` (``<controller>/none``),
* its **tuned constant**: the best constant parameters of the same controller found offline
  on the training draws (``<controller>_tuned/none``, ``controller.tuning=tuned``): beating
  the fixed start shows tuning, beating the tuned constant shows adaptation, and
* the **strongest baseline of its kind** (:data:`STRONGEST_BASELINE`): the SIMC-tuned PID
  (``pid_simc/none``) for RL-PID, the fixed MPC (``mpc/none``) for RL-MPC.

A trained job and the job it is compared with share the seed, hence the evaluation seed
(``seed + eval.seed_offset``) and the same plants, channel draws and attack windows: the
difference of a KPI between them is a *paired* difference. Its mean over the seeds both
configurations have, and the 95 % percentile-bootstrap CI of that mean, give the verdict:
``better`` or ``worse`` when the CI excludes 0 (in the KPI's good or bad direction),
``undecided`` when it contains 0 or fewer than two seeds pair up.

Pure functions on the report's configurations (anything with ``label``, ``controller``,
``algo``, ``trained`` and ``jobs`` whose items have ``seed`` and
``kpis[scenario][kpi]``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cps_bench.evaluation.kpi import KPI_DIRECTION
from cps_bench.records.csv_table import write_rows
from cps_bench.report.stats import BOOT_SEED, CI_LEVEL, N_BOOT, bootstrap_ci, sig3

PAIRED_METRICS: tuple[tuple[str, str], ...] = (
    ("all", "mse"),
    ("all_heldout", "mse"),
    ("all", "rei"),
)
"""``(scenario row, KPI)`` of the headline paired table: in-distribution and held-out MSE, ReI."""
SCENARIO_KPI = "mse"
"""The KPI of the per-scenario rows of ``paired.csv`` (the forest plot's)."""
STRONGEST_BASELINE: dict[str, str] = {"pid": "pid_simc/none", "mpc": "mpc/none"}
"""The strongest baseline of each learnable controller's kind."""
PAIRED_COLUMNS = (
    "config",
    "comparison",
    "reference",
    "metric",
    "direction",
    "n_seeds",
    "seeds",
    "config_mean",
    "reference_mean",
    "diff_mean",
    "diff_lo",
    "diff_hi",
    "rel_diff_pct",
    "verdict",
)
"""Columns of ``paired.csv``, one row per (trained configuration, comparison, metric)."""


@dataclass(frozen=True)
class PairedDiff:
    """Mean and CI over seeds of a paired difference ``config - reference``."""

    seeds: tuple[int, ...]
    config_mean: float
    reference_mean: float
    mean: float
    lo: float
    hi: float

    @property
    def n(self) -> int:
        return len(self.seeds)


@dataclass(frozen=True)
class PairedRow:
    """One row of the paired table."""

    config: str
    comparison: str  # "fixed start" | "tuned constant" | "strongest baseline"
    reference: str
    metric: str  # "<scenario>.<kpi>"
    direction: str  # "min" | "max"
    diff: PairedDiff
    verdict: str  # "better" | "worse" | "undecided"

    def csv_row(self) -> dict[str, object]:
        d = self.diff
        rel = 100.0 * d.mean / abs(d.reference_mean) if d.reference_mean else math.nan
        return {
            "config": self.config,
            "comparison": self.comparison,
            "reference": self.reference,
            "metric": self.metric,
            "direction": self.direction,
            "n_seeds": d.n,
            "seeds": ";".join(str(s) for s in d.seeds),
            "config_mean": d.config_mean,
            "reference_mean": d.reference_mean,
            "diff_mean": d.mean,
            "diff_lo": d.lo,
            "diff_hi": d.hi,
            "rel_diff_pct": rel,
            "verdict": self.verdict,
        }


def by_seed(config, scenario: str, key: str) -> dict[int, float]:
    """``{seed: value}`` of one KPI of a configuration (finite values; first job per seed)."""
    out: dict[int, float] = {}
    for job in config.jobs:
        v = float(job.kpis.get(scenario, {}).get(key, math.nan))
        if job.seed not in out and math.isfinite(v):
            out[job.seed] = v
    return out


def paired_diff(
    a: Mapping[int, float], b: Mapping[int, float], n_boot: int = N_BOOT, seed: int = BOOT_SEED
) -> PairedDiff:
    """``a - b`` on the seeds both have: means, mean difference and its bootstrap CI."""
    seeds = tuple(sorted(set(a) & set(b)))
    if not seeds:
        return PairedDiff((), math.nan, math.nan, math.nan, math.nan, math.nan)
    d = [a[s] - b[s] for s in seeds]
    mean, lo, hi = bootstrap_ci(d, n_boot, seed=seed)
    return PairedDiff(
        seeds,
        float(np.mean([a[s] for s in seeds])),
        float(np.mean([b[s] for s in seeds])),
        mean,
        lo,
        hi,
    )


ZERO_TOL = 1e-12
"""A CI bound within this of 0 counts as 0 (rounding of identical values is no effect)."""


def sign_verdict(lo: float, hi: float, n: int) -> int:
    """+1 if the CI ``[lo, hi]`` lies above 0, -1 if below, 0 if it contains 0 or ``n < 2``."""
    if n < 2 or not (math.isfinite(lo) and math.isfinite(hi)):
        return 0
    return 1 if lo > ZERO_TOL else -1 if hi < -ZERO_TOL else 0


def verdict(diff: PairedDiff, direction: str) -> str:
    """``better`` / ``worse`` / ``undecided`` of ``config - reference`` for a KPI direction."""
    s = sign_verdict(diff.lo, diff.hi, diff.n)
    if s == 0:
        return "undecided"
    good = s < 0 if direction == "min" else s > 0
    return "better" if good else "worse"


def references(config) -> list[tuple[str, str]]:
    """``(comparison, reference label)`` of a trained configuration."""
    out = [("fixed start", f"{config.controller}/none")]
    out.append(("tuned constant", f"{config.controller}_tuned/none"))
    if config.controller in STRONGEST_BASELINE:
        out.append(("strongest baseline", STRONGEST_BASELINE[config.controller]))
    return out


def paired_table(
    configs: Sequence,
    metrics: Sequence[tuple[str, str]] = PAIRED_METRICS,
    n_boot: int = N_BOOT,
    seed: int = BOOT_SEED,
) -> list[PairedRow]:
    """The "does learning help?" rows: every trained configuration × comparison × metric.

    A comparison whose reference is not in the sweep is left out.
    """
    by_label = {c.label: c for c in configs}
    rows = []
    for c in configs:
        if not c.trained:
            continue
        for comparison, ref_label in references(c):
            ref = by_label.get(ref_label)
            if ref is None:
                continue
            for scenario, key in metrics:
                diff = paired_diff(
                    by_seed(c, scenario, key), by_seed(ref, scenario, key), n_boot, seed
                )
                direction = KPI_DIRECTION.get(key, "min")
                rows.append(
                    PairedRow(
                        c.label,
                        comparison,
                        ref_label,
                        f"{scenario}.{key}",
                        direction,
                        diff,
                        verdict(diff, direction),
                    )
                )
    return rows


def scenario_metrics(scenario_names: Sequence[str]) -> list[tuple[str, str]]:
    """:data:`PAIRED_METRICS`, then ``(scenario, SCENARIO_KPI)`` of every other scenario row.

    ``scenario_names``: the sweep's rows (:func:`cps_bench.report.build.scenarios_of`); the
    per-scenario rows of ``paired.csv`` are the numbers of the forest plot
    (:func:`cps_bench.report.plots.forest_figure`).
    """
    head = list(PAIRED_METRICS)
    rows = [(sc, SCENARIO_KPI) for sc in scenario_names if (sc, SCENARIO_KPI) not in head]
    return head + rows


def headline(rows: Sequence[PairedRow]) -> list[PairedRow]:
    """The rows of :data:`PAIRED_METRICS` (the kpis.md table), in their order."""
    keep = {f"{sc}.{k}" for sc, k in PAIRED_METRICS}
    return [r for r in rows if r.metric in keep]


def write_paired_csv(path: Path, rows: Sequence[PairedRow]) -> Path:
    """``paired.csv``: :data:`PAIRED_COLUMNS`, one line per row."""
    return write_rows(path, PAIRED_COLUMNS, (row.csv_row() for row in rows))


def _num(x: float) -> str:
    return sig3(x, sign=True)


def _cell(row: PairedRow | None) -> str:
    if row is None or row.diff.n == 0:
        return "—"
    d = row.diff
    ci = f" [{_num(d.lo)}, {_num(d.hi)}]" if d.n > 1 else ""
    return f"{_num(d.mean)}{ci} **{row.verdict}**"


def paired_md(rows: Sequence[PairedRow], n_boot: int = N_BOOT) -> list[str]:
    """The kpis.md section: one line per (configuration, comparison), one column per metric
    of :data:`PAIRED_METRICS` (the per-scenario rows are drawn in ``forest.png``)."""
    rows = headline(rows)
    lines = ["## Does learning help? (paired over seeds)", ""]
    if not rows:
        return lines + ["No trained configuration with its fixed start in the sweep.", ""]
    lines.append(
        "Difference trained − reference per seed (same seed, so the same evaluation draws), "
        f"mean over the paired seeds and its {CI_LEVEL:.0%} percentile-bootstrap CI "
        f"({n_boot} resamples); **better** / **worse** when the CI excludes 0, "
        "**undecided** otherwise. MSE: lower is better; ReI: higher is better. "
        "Fixed start = the same controller with `algo=none`; tuned constant = its best "
        "constant parameters found offline on the training draws (`controller.tuning=tuned`: "
        "beating it shows adaptation, not only tuning); strongest baseline = "
        + ", ".join(f"`{v}` for RL-{k.upper()}" for k, v in STRONGEST_BASELINE.items())
        + ". Every number in `paired.csv`, which also holds the MSE of every scenario "
        "(drawn in `forest.png`)."
    )
    lines.append("")
    metrics = list(dict.fromkeys(r.metric for r in rows))
    cells: dict[tuple[str, str, str], dict[str, PairedRow]] = {}
    for r in rows:
        cells.setdefault((r.config, r.comparison, r.reference), {})[r.metric] = r
    header = ["configuration", "vs", "seeds", *(f"Δ {m}" for m in metrics)]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for (config, comparison, ref), by_metric in cells.items():
        n = max(r.diff.n for r in by_metric.values())
        row = [f"`{config}`", f"{comparison} `{ref}`", str(n)]
        row += [_cell(by_metric.get(m)) for m in metrics]
        lines.append("| " + " | ".join(row) + " |")
    counts = {v: sum(r.verdict == v for r in rows) for v in ("better", "worse", "undecided")}
    lines += ["", "Verdicts: " + ", ".join(f"{n} {v}" for v, n in counts.items()) + ".", ""]
    return lines
