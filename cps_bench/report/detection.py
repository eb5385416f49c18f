"""Report section on attack detection: the resilient response against no detector, paired.

A run with a detector is a configuration of its own, ``<controller>+<detector>-<response>``
(e.g. ``mpc+cusum-model/none``); its *twin* is the same configuration without the
detector (``mpc/none``). Twins share the seed, hence the evaluation draws, so the
difference of a KPI between them is paired; its mean over seeds and 95 % bootstrap CI
give the verdict (:mod:`cps_bench.report.paired`).

Output: ``detection.csv`` (one row per detector configuration × scenario: paired MSE
difference and the detection KPIs), a "Detection" section of ``kpis.md`` (with the
benchmark's target: MSE in drift and FDI −40 % or better for the fixed MPC and PID, at
most one false alarm per minute in ``none``) and ``roc_<detector>.png``: detection rate
against false alarms per minute over thresholds (``eval/roc.csv`` of each run, the
recorded residuals replayed at multiples of the calibrated threshold; the threshold in
force is marked).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cps_bench.evaluation.kpi_detection import DETECTION_KEYS, ISOLATION_KEYS
from cps_bench.records.csv_table import write_rows
from cps_bench.report.paired import by_seed, paired_diff, verdict
from cps_bench.report.stats import BOOT_SEED, N_BOOT, bootstrap_ci

TARGET_CONTROLLERS = ("mpc", "pid")
TARGET_SCENARIOS = ("drift", "fdi")
TARGET_REDUCTION_PCT = 40.0
TARGET_FALSE_ALARMS = 1.0  # per minute, scenario none
COLUMNS = (
    "config",
    "twin",
    "scenario",
    "n_seeds",
    "mse",
    "twin_mse",
    "diff_mean",
    "diff_lo",
    "diff_hi",
    "rel_diff_pct",
    "verdict",
    *(f"{k}{s}" for k in (*DETECTION_KEYS, *ISOLATION_KEYS) for s in ("", "_lo", "_hi")),
)


def split(label: str) -> tuple[str, str | None]:
    """``("mpc/none", "cusum-model")`` of ``"mpc+cusum-model/none"``; no detector: ``None``."""
    ctrl, _, rest = label.partition("/")
    base, sep, variant = ctrl.partition("+")
    return (f"{base}/{rest}" if rest else base), (variant if sep else None)


def _scenarios(configs: Sequence) -> list[str]:
    found = dict.fromkeys(s for c in configs for j in c.jobs for s in j.kpis)
    head = [s for s in ("all", "all_heldout") if s in found]
    return head + [s for s in found if s not in head]


def pair_rows(configs: Sequence, n_boot: int = N_BOOT, seed: int = BOOT_SEED) -> list[dict]:
    """One row per (detector configuration, scenario) whose twin is in the sweep."""
    by_label = {c.label: c for c in configs}
    rows = []
    for c in configs:
        twin_label, variant = split(c.label)
        twin = by_label.get(twin_label)
        if variant is None or twin is None:
            continue
        for sc in _scenarios([c, twin]):
            d = paired_diff(by_seed(c, sc, "mse"), by_seed(twin, sc, "mse"), n_boot, seed)
            rel = 100.0 * d.mean / abs(d.reference_mean) if d.reference_mean else math.nan
            row = {
                "config": c.label,
                "twin": twin_label,
                "scenario": sc,
                "n_seeds": d.n,
                "mse": d.config_mean,
                "twin_mse": d.reference_mean,
                "diff_mean": d.mean,
                "diff_lo": d.lo,
                "diff_hi": d.hi,
                "rel_diff_pct": rel,
                "verdict": verdict(d, "min"),
            }
            for k in (*DETECTION_KEYS, *ISOLATION_KEYS):
                row[k], row[f"{k}_lo"], row[f"{k}_hi"] = bootstrap_ci(
                    c.values(sc, k), n_boot, seed=seed
                )
            rows.append(row)
    return rows


def target_checks(rows: Sequence[dict]) -> list[dict]:
    """The benchmark's target per detector configuration of the fixed MPC and PID."""
    out = []
    by = {(r["config"], r["scenario"]): r for r in rows}
    for config in dict.fromkeys(r["config"] for r in rows):
        twin, variant = split(config)
        if twin.split("/")[0] not in TARGET_CONTROLLERS or not twin.endswith("/none"):
            continue
        rel = {
            sc: by.get((config, sc), {}).get("rel_diff_pct", math.nan) for sc in TARGET_SCENARIOS
        }
        fa = by.get((config, "none"), {}).get("false_alarms_per_min", math.nan)
        met = all(v <= -TARGET_REDUCTION_PCT for v in rel.values()) and fa <= TARGET_FALSE_ALARMS
        out.append(
            {
                "config": config,
                **{f"{sc}_rel_pct": v for sc, v in rel.items()},
                "fa_none": fa,
                "met": met,
            }
        )
    return out


def write_csv(path: Path, rows: Sequence[dict]) -> Path:
    return write_rows(path, COLUMNS, rows)


def _n(x: float, spec: str = ".3g") -> str:
    return format(x, spec) if math.isfinite(x) else "–"


def detection_md(rows: Sequence[dict], checks: Sequence[dict]) -> list[str]:
    """The "Detection" section of ``kpis.md``."""
    if not rows:
        return []
    lines = [
        "## Detection: resilient response against no detector",
        "",
        "MSE with the detector against its twin without (same controller and seed, hence the "
        "same evaluation draws): paired difference, mean and 95 % bootstrap CI over seeds; "
        "verdict `better`/`worse` when the CI excludes 0. Detection KPIs against the "
        "ground-truth attack flag, mean [CI] over seeds (`det_rate`: episodes with an alarm "
        "onset inside the attack window; `FA/min`: alarm onsets outside the windows per "
        "minute; `delay`: first onset in the window − attack start).",
        "",
    ]
    iso = any(math.isfinite(r.get("iso_acc", math.nan)) for r in rows)
    if iso:
        lines += [
            "Isolation (`detector.response=isolate`): `iso_acc`, the share of attacked "
            "episodes with a decision in the window whose first decision names the attacked "
            "channel (sensor or actuator), mean over seeds.",
            "",
        ]
    head = "| config | scenario | MSE | twin MSE | Δ [CI] | Δ % | verdict | det_rate | FA/min | delay [s] |"
    lines += [
        head + (" iso_acc |" if iso else ""),
        "|---|---|---:|---:|---|---:|---|---:|---:|---:|" + ("---:|" if iso else ""),
    ]
    for r in rows:
        lines.append(
            f"| {r['config']} | {r['scenario']} | {_n(r['mse'])} | {_n(r['twin_mse'])} | "
            f"{_n(r['diff_mean'], '+.3g')} [{_n(r['diff_lo'], '+.3g')}, {_n(r['diff_hi'], '+.3g')}] | "
            f"{_n(r['rel_diff_pct'], '+.1f')} | {r['verdict']} | {_n(r['det_rate'], '.2f')} | "
            f"{_n(r['false_alarms_per_min'], '.2f')} | {_n(r['det_delay_s'], '.2f')} |"
            + (f" {_n(r.get('iso_acc', math.nan), '.2f')} |" if iso else "")
        )
    if checks:
        lines += [
            "",
            f"**Target**: MSE in {' and '.join(TARGET_SCENARIOS)} at least "
            f"{TARGET_REDUCTION_PCT:.0f} % below the twin's, at most {TARGET_FALSE_ALARMS:g} "
            "false alarm per minute in `none`:",
            "",
            "| config | "
            + " | ".join(f"{sc} Δ %" for sc in TARGET_SCENARIOS)
            + " | FA/min (none) | target |",
            "|---|" + "---:|" * len(TARGET_SCENARIOS) + "---:|---|",
        ]
        for c in checks:
            cells = " | ".join(_n(c[f"{sc}_rel_pct"], "+.1f") for sc in TARGET_SCENARIOS)
            lines.append(
                f"| {c['config']} | {cells} | {_n(c['fa_none'], '.2f')} | {'met' if c['met'] else 'not met'} |"
            )
    lines.append("")
    return lines


def read_roc(job_dir: Path) -> list[dict]:
    p = job_dir / "eval" / "roc.csv"
    if not p.is_file():
        return []
    with p.open(newline="") as f:
        return [
            {k: (v if k == "scenario" else float(v)) for k, v in row.items()}
            for row in csv.DictReader(f)
        ]


def roc_curves(configs: Sequence) -> dict[str, dict[str, dict[str, np.ndarray]]]:
    """``{config: {scenario: [factor, det_rate, fa_none] arrays}}`` averaged over seeds.

    The false alarms on the x axis are those of the ``none`` scenario at the same factor.
    """
    out = {}
    for c in configs:
        if split(c.label)[1] is None:
            continue
        acc: dict[tuple[str, float], list[tuple[float, float]]] = {}
        for job in c.jobs:
            rows = read_roc(job.path)
            fa = {r["factor"]: r["false_alarms_per_min"] for r in rows if r["scenario"] == "none"}
            for r in rows:
                if r["scenario"] != "none" and r["factor"] in fa:
                    acc.setdefault((r["scenario"], r["factor"]), []).append(
                        (r["det_rate"], fa[r["factor"]])
                    )
        curves: dict[str, dict[str, np.ndarray]] = {}
        for (sc, f), pts in sorted(acc.items()):
            a = np.asarray(pts, float)
            d = curves.setdefault(sc, {"factor": [], "det_rate": [], "fa": []})
            d["factor"].append(f)
            d["det_rate"].append(np.nanmean(a[:, 0]))
            d["fa"].append(np.nanmean(a[:, 1]))
        if curves:
            out[c.label] = {
                sc: {k: np.asarray(v) for k, v in d.items()} for sc, d in curves.items()
            }
    return out


def roc_figures(out: Path, configs: Sequence) -> list[Path]:
    """``roc_<detector>.png``: one panel per configuration, one curve per attacked scenario."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cps_bench.report.plots import save_png

    curves = roc_curves(configs)
    by_det: dict[str, list[str]] = {}
    for label in curves:
        by_det.setdefault(split(label)[1].split("-")[0], []).append(label)
    # one colour per scenario, the same in every panel (tab20: the 13 scenarios stay distinct)
    names = sorted({sc for c in curves.values() for sc in c})
    colour = {sc: plt.get_cmap("tab20")(i % 20) for i, sc in enumerate(names)}
    files = []
    for det, labels in by_det.items():
        n = len(labels)
        cols = min(n, 4)
        rows = math.ceil(n / cols)
        fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.8 * rows), squeeze=False)
        for ax, label in zip(axes.flat, labels):
            for sc, d in curves[label].items():
                o = np.argsort(d["fa"])
                (line,) = ax.plot(
                    d["fa"][o], d["det_rate"][o], marker=".", lw=1.0, label=sc, color=colour[sc]
                )
                i = np.flatnonzero(np.isclose(d["factor"], 1.0))
                if i.size:
                    ax.plot(
                        d["fa"][i], d["det_rate"][i], "o", mfc="none", color=line.get_color(), ms=8
                    )
            ax.axvline(TARGET_FALSE_ALARMS, color="grey", lw=0.6, ls=":")
            ax.set_title(label, fontsize=8)
            ax.set_xscale("symlog", linthresh=1.0)
            ax.set_xlim(left=0.0)
            ax.set_ylim(-0.03, 1.03)
            ax.set_xlabel("false alarms / min (none)", fontsize=7)
            ax.set_ylabel("detection rate", fontsize=7)
            ax.legend(fontsize=6, loc="lower right")
        for ax in list(axes.flat)[n:]:
            ax.axis("off")
        fig.suptitle(
            f"{det}: detection rate (alarm onset inside the window) vs false alarms, thresholds "
            "0.25-8 x calibrated (circled)",
            fontsize=9,
        )
        fig.tight_layout()
        path = out / f"roc_{det}.png"
        save_png(fig, path, dpi=110, bbox_inches=None)
        plt.close(fig)
        files.append(path)
    return files


def write(out: Path, configs: Sequence, n_boot: int = N_BOOT, seed: int = BOOT_SEED):
    """``(files, kpis.md lines)`` of the detection part of the report (empty without detectors)."""
    rows = pair_rows(configs, n_boot, seed)
    if not rows and not any(split(c.label)[1] for c in configs):
        return [], []
    files = [write_csv(out / "detection.csv", rows)]
    files += roc_figures(out, configs)
    return files, detection_md(rows, target_checks(rows))
