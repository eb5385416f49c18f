"""Robustness curves of a sweep: each configuration's KPIs against the attack's magnitude.

A job run with a magnitude ladder (``eval.magnitudes``, docs/robustness.md) has, besides its
scenario rows, the rows ``<scenario>@<m>x``: the scenario at ``m`` times its magnitude, on the
same evaluation draws. From them the report gives, per configuration and scenario:

* the **curves**: MSE and ReI against ``m``, mean over seeds with the 95 % percentile-bootstrap
  CI of that mean; for a trained configuration also the paired difference to its fixed start
  (``<controller>/none``, the same seeds) per rung, with its CI
  (:func:`cps_bench.report.paired.paired_diff`), in ``robustness_curves.csv`` and
  ``robustness_<scenario>.png``;
* the **doubling magnitude**: the ``m`` at which the mean MSE first reaches twice the
  configuration's attack-free MSE (its ``none`` row, mean over the same seeds), linear
  between the two rungs around the crossing (:func:`doubling_magnitude`); "beyond the
  ladder" when no rung reaches it, "at or below" the first rung when that one already does.
  In ``robustness.csv`` and a "Robustness" section of ``kpis.md``.

Pure functions on the report's configurations (``label``, ``controller``, ``trained``,
``jobs`` with ``seed`` and ``kpis[scenario][kpi]``); nothing is written for a sweep without
rungs.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cps_bench.config.scenarios import parse_rung
from cps_bench.records.csv_table import write_rows
from cps_bench.report.paired import by_seed, paired_diff
from cps_bench.report.stats import BOOT_SEED, CI_LEVEL, N_BOOT, bootstrap_ci, sig3

log = logging.getLogger(__name__)

CURVE_KPIS = ("mse", "rei")
"""The KPIs drawn against the magnitude."""
CURVE_COLUMNS = (
    "config",
    "scenario",
    "magnitude",
    "n_seeds",
    *(f"{k}_{s}" for k in CURVE_KPIS for s in ("mean", "lo", "hi")),
    "reference",
    *(f"d{k}_{s}" for k in CURVE_KPIS for s in ("mean", "lo", "hi")),
)
"""Columns of ``robustness_curves.csv``: one row per (configuration, scenario, rung); the
``d<kpi>`` columns are the paired difference to ``reference`` (the fixed start; trained
configurations only, else empty reference and NaN)."""
DOUBLING_COLUMNS = (
    "config",
    "controller",
    "scenario",
    "n_seeds",
    "mse_none",
    "magnitudes",
    "doubling_magnitude",
    "doubling",
)
"""Columns of ``robustness.csv``: one row per (configuration, scenario with rungs);
``doubling`` is ``interpolated``, ``at_or_below_ladder``, ``beyond_ladder`` or ``no_none_row``;
``doubling_magnitude`` the interpolated ``m`` (NaN unless interpolated; the first rung when at
or below)."""


def ladders(configs: Sequence) -> dict[str, list[tuple[float, str]]]:
    """``{scenario: [(m, row name), ...]}`` of every rung found, sorted by ``m``."""
    found: dict[str, dict[float, str]] = {}
    for c in configs:
        for j in c.jobs:
            for name in j.kpis:
                base, m = parse_rung(name)
                if m is not None:
                    found.setdefault(base, {}).setdefault(m, name)
    return {sc: sorted(rungs.items()) for sc, rungs in found.items()}


def doubling_magnitude(
    magnitudes: Sequence[float], mse: Sequence[float], mse_none: float
) -> tuple[float, str]:
    """The magnitude at which ``mse`` first reaches ``2 mse_none`` along the ladder.

    ``(m, "interpolated")``: linear between the last rung below and the first at or above the
    target (``m_i + (2 mse_none - mse_i) (m_{i+1} - m_i) / (mse_{i+1} - mse_i)``);
    ``(m_0, "at_or_below_ladder")`` when the first rung is already there; ``(nan,
    "beyond_ladder")`` when no rung is (rungs with a non-finite MSE are left out);
    ``(nan, "no_none_row")`` without a finite attack-free MSE.
    """
    if not math.isfinite(mse_none):
        return math.nan, "no_none_row"
    target = 2.0 * mse_none
    pts = sorted((float(m), float(v)) for m, v in zip(magnitudes, mse, strict=True))
    pts = [(m, v) for m, v in pts if math.isfinite(v)]
    for i, (m, v) in enumerate(pts):
        if v >= target:
            if i == 0:
                return m, "at_or_below_ladder"
            m0, v0 = pts[i - 1]
            return m0 + (target - v0) * (m - m0) / (v - v0), "interpolated"
    return math.nan, "beyond_ladder"


def _mean_ci(values: Sequence[float], n_boot: int, seed: int) -> tuple[float, float, float]:
    vals = [v for v in values if math.isfinite(v)]
    return bootstrap_ci(vals, n_boot, seed=seed) if vals else (math.nan,) * 3


def curve_rows(configs: Sequence, n_boot: int = N_BOOT, seed: int = BOOT_SEED) -> list[dict]:
    """One row per (configuration, scenario, rung): see :data:`CURVE_COLUMNS`."""
    by_label = {c.label: c for c in configs}
    rows = []
    for sc, rungs in ladders(configs).items():
        for c in configs:
            ref = by_label.get(f"{c.controller}/none") if c.trained else None
            for m, name in rungs:
                vals = {k: by_seed(c, name, k) for k in CURVE_KPIS}
                if not any(vals.values()):
                    continue
                row = {"config": c.label, "scenario": sc, "magnitude": m}
                row["n_seeds"] = len(vals["mse"])
                for k in CURVE_KPIS:
                    mean, lo, hi = _mean_ci(list(vals[k].values()), n_boot, seed)
                    row.update({f"{k}_mean": mean, f"{k}_lo": lo, f"{k}_hi": hi})
                row["reference"] = ref.label if ref is not None else ""
                for k in CURVE_KPIS:
                    d = paired_diff(vals[k], by_seed(ref, name, k), n_boot, seed) if ref else None
                    row.update(
                        {
                            f"d{k}_mean": d.mean if d else math.nan,
                            f"d{k}_lo": d.lo if d else math.nan,
                            f"d{k}_hi": d.hi if d else math.nan,
                        }
                    )
                rows.append(row)
    return rows


def doubling_rows(configs: Sequence) -> list[dict]:
    """One row per (configuration, scenario with rungs): see :data:`DOUBLING_COLUMNS`.

    The attack-free MSE and each rung's are means over the seeds that have both.
    """
    rows = []
    for sc, rungs in ladders(configs).items():
        for c in configs:
            none = by_seed(c, "none", "mse")
            per_rung = [by_seed(c, name, "mse") for _, name in rungs]
            if not any(per_rung):
                continue
            ms = [m for (m, _), r in zip(rungs, per_rung, strict=True) if r]
            per_rung = [r for r in per_rung if r]
            seeds = set(none).intersection(*per_rung)
            if seeds:
                mse_none = float(np.mean([none[s] for s in seeds]))
                mse = [float(np.mean([r[s] for s in seeds])) for r in per_rung]
            else:  # no attack-free row on these seeds
                mse_none, mse = math.nan, [math.nan] * len(ms)
            m, how = doubling_magnitude(ms, mse, mse_none)
            rows.append(
                {
                    "config": c.label,
                    "controller": c.controller,
                    "scenario": sc,
                    "n_seeds": len(seeds),
                    "mse_none": mse_none,
                    "magnitudes": ";".join(f"{x:g}" for x in ms),
                    "doubling_magnitude": m,
                    "doubling": how,
                }
            )
    return rows


def _cell(row: dict) -> str:
    how, m = row["doubling"], row["doubling_magnitude"]
    if how == "interpolated":
        return f"{sig3(m)}×"
    if how == "at_or_below_ladder":
        return f"≤ {sig3(m)}×"
    if how == "beyond_ladder":
        return f"> {row['magnitudes'].split(';')[-1]}× (beyond the ladder)"
    return "— (no `none` row)"


def robustness_md(rows: Sequence[dict], n_boot: int = N_BOOT) -> list[str]:
    """The kpis.md section: the doubling magnitude per configuration (rows) and scenario."""
    if not rows:
        return []
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    configs = list(dict.fromkeys(r["config"] for r in rows))
    by = {(r["config"], r["scenario"]): r for r in rows}
    ladder = sorted({float(x) for r in rows for x in r["magnitudes"].split(";") if x})
    lines = [
        "## Robustness: the magnitude at which MSE doubles",
        "",
        "Each scenario with a magnitude at the multiples "
        f"{', '.join(f'{x:g}' for x in ladder)} of it (`eval.magnitudes`, the same evaluation "
        "draws at every rung). A cell is the multiple at which the configuration's mean MSE "
        "first reaches twice its attack-free (`none`) MSE, linear between the two rungs "
        "around the crossing; `≤`: the first rung already doubles it; `>`: no rung does "
        "(beyond the ladder). The curves of MSE and ReI against the magnitude, with "
        f"{CI_LEVEL:.0%} bootstrap CIs over seeds ({n_boot} resamples) and each trained "
        "configuration's paired difference to its fixed start per rung: "
        "`robustness_curves.csv`, `robustness_<scenario>.png`.",
        "",
        "| configuration | MSE `none` | " + " | ".join(f"{sc}" for sc in scenarios) + " |",
        "|" + "---|" * (len(scenarios) + 2),
    ]
    for label in configs:
        first = next(r for r in rows if r["config"] == label)
        cells = [_cell(by[(label, sc)]) if (label, sc) in by else "—" for sc in scenarios]
        lines.append(f"| `{label}` | {sig3(first['mse_none'])} | " + " | ".join(cells) + " |")
    return lines + [""]


def figures(out: Path, rows: Sequence[dict]) -> list[Path]:
    """``robustness_<scenario>.png``: MSE and ReI against the magnitude, one line per
    configuration with its CI band; with trained configurations also their paired
    differences to the fixed start."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cps_bench.report.plots import save_png

    files = []
    labels = list(dict.fromkeys(r["config"] for r in rows))
    colour = {lab: plt.get_cmap("tab10")(i % 10) for i, lab in enumerate(labels)}
    for sc in dict.fromkeys(r["scenario"] for r in rows):
        mine = [r for r in rows if r["scenario"] == sc]
        paired = any(r["reference"] for r in mine)
        panels = [(k, "") for k in CURVE_KPIS] + ([(k, "d") for k in CURVE_KPIS] if paired else [])
        fig, axes = plt.subplots(1, len(panels), figsize=(3.4 * len(panels), 3.0), squeeze=False)
        for ax, (k, d) in zip(axes.flat, panels):
            for lab in labels:
                pts = sorted((r for r in mine if r["config"] == lab), key=lambda r: r["magnitude"])
                if d and not any(r["reference"] for r in pts):
                    continue
                if not pts:
                    continue
                m = np.array([r["magnitude"] for r in pts])
                y = np.array([r[f"{d}{k}_mean"] for r in pts])
                lo = np.array([r[f"{d}{k}_lo"] for r in pts])
                hi = np.array([r[f"{d}{k}_hi"] for r in pts])
                ax.plot(m, y, marker=".", lw=1.2, color=colour[lab], label=lab)
                ax.fill_between(m, lo, hi, color=colour[lab], alpha=0.2, lw=0)
            if d:
                ax.axhline(0.0, color="grey", lw=0.6, ls=":")
            ax.set_xscale("log", base=2)
            ladder = sorted({r["magnitude"] for r in mine})
            ax.set_xticks(ladder, [f"{m:g}" for m in ladder])
            ax.minorticks_off()
            ax.set_xlabel("magnitude (× nominal)", fontsize=7)
            name = k.upper() if k == "mse" else "ReI"
            ax.set_title(f"Δ{name} vs fixed start" if d else name, fontsize=8)
            ax.tick_params(labelsize=7)
        axes.flat[0].legend(fontsize=6)
        fig.suptitle(f"{sc}: KPIs against the attack's magnitude ({CI_LEVEL:.0%} CI)", fontsize=9)
        fig.tight_layout()
        path = out / f"robustness_{sc}.png"
        save_png(fig, path, dpi=110, bbox_inches=None)
        plt.close(fig)
        files.append(path)
    return files


def write(
    out: Path, configs: Sequence, n_boot: int = N_BOOT, seed: int = BOOT_SEED
) -> tuple[list[Path], list[str]]:
    """``(files, kpis.md lines)`` of the robustness part of the report (empty without rungs)."""
    if not ladders(configs):
        return [], []
    curves = curve_rows(configs, n_boot, seed)
    doubling = doubling_rows(configs)
    files = [
        write_rows(out / "robustness.csv", DOUBLING_COLUMNS, doubling),
        write_rows(out / "robustness_curves.csv", CURVE_COLUMNS, curves),
    ]
    md = robustness_md(doubling, n_boot)
    try:
        files += figures(out, curves)
    except Exception as exc:  # a broken figure must not cost the tables
        log.exception("report figure robustness failed")
        md += [f"(figure robustness failed: {type(exc).__name__}: {exc})", ""]
    return files, md
