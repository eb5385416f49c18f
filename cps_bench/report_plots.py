"""Figures of a sweep report (matplotlib, Agg backend); the data comes from ``cps_bench.report``.

The drawing functions (:func:`radar`, :func:`dynamic_response`, :func:`error_bars`,
:func:`training_curves`) take plain numbers/arrays, write one PNG and return a small description
of what they drew, so tests can check the figures without looking at pixels. The ``*_figure(s)``
/ :func:`radars` functions assemble them from the configurations of a sweep, append the files to
the :class:`~cps_bench.report.ReportResult` and note what could not be drawn.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from cps_bench import atomic  # noqa: E402
from cps_bench.kpi import RADAR_KPIS  # noqa: E402
from cps_bench.registry import CONTROLLERS, REWARDS  # noqa: E402
from cps_bench.report_stats import Table, curve_band, normalise  # noqa: E402
from cps_bench.report_types import (  # noqa: E402
    Configuration,
    RadarInfo,
    ReportResult,
    baselines,
    kpi_label,
    scenarios,
)

RL_COLORS = ("tab:blue", "tab:red", "tab:green", "tab:cyan")
DPI = 120


def save_png(fig, path: Path, dpi: int = DPI, **kwargs) -> Path:
    """``fig.savefig`` as PNG, atomically (:mod:`cps_bench.atomic`); ``bbox_inches="tight"``."""
    with atomic.replacing(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi, **{"bbox_inches": "tight", **kwargs})
    return path


def baseline_style(controller: str) -> dict:
    """Line style of a baseline: the controller's (or its variant's) registered ``style``."""
    for entry in CONTROLLERS.entries():
        if controller == entry.name and "style" in entry.meta:
            return dict(entry.style)
        if controller in entry.meta.get("variants", {}):
            return dict(entry.variants[controller])
    return {"ls": "--"}


def _color(name: str, i: int) -> str:
    return REWARDS[name].color if name in REWARDS else f"C{i % 10}"


def radar(
    path: Path, title: str, axis_labels: Sequence[str], series: Mapping[str, Sequence[float]]
) -> RadarInfo:
    """One closed polygon per series over ``axis_labels`` (values in [0, 1], outward = better)."""
    n = len(axis_labels)
    angles = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    fig = plt.figure(figsize=(6.8, 6.4))
    ax = fig.add_subplot(projection="polar")
    ax.set_theta_offset(np.pi / 2)
    ax.set_theta_direction(-1)
    for i, (name, vals) in enumerate(series.items()):
        v = np.nan_to_num(np.asarray(vals, dtype=float), nan=0.0)
        a, v = np.append(angles, angles[0]), np.append(v, v[0])
        ax.plot(a, v, color=_color(name, i), lw=1.8, marker="o", ms=3.5, label=name)
        ax.fill(a, v, color=_color(name, i), alpha=0.08)
    ax.set_xticks(angles)
    ax.set_xticklabels(list(axis_labels), fontsize=9)
    ax.set_ylim(0.0, 1.05)
    ax.set_yticks([0.25, 0.5, 0.75, 1.0])
    ax.set_yticklabels(["0.25", "0.5", "0.75", "1"], fontsize=7, color="0.4")
    n_polygons = len(ax.get_lines())
    ax.legend(loc="upper right", bbox_to_anchor=(1.28, 1.12), title="reward", fontsize=8)
    ax.set_title(title, fontsize=10, pad=24)
    fig.tight_layout()
    save_png(fig, path)
    plt.close(fig)
    return RadarInfo(
        path=path,
        axis_labels=tuple(axis_labels),
        series={k: [float(x) for x in v] for k, v in series.items()},
        n_polygons=n_polygons,
    )


@dataclass(frozen=True)
class Trace:
    """One controller's output in :func:`dynamic_response`.

    Attributes:
        label: legend entry.
        kind: ``"rl"`` (thick, solid) or the baseline's controller name (thin, dashed).
        data: ``{scenario: (t, y)}``.
    """

    label: str
    kind: str
    data: dict[str, tuple[np.ndarray, np.ndarray]]


def _attack_spans(t: np.ndarray, attack: np.ndarray) -> list[tuple[float, float]]:
    """Contiguous ``attack > 0.5`` runs as ``(t_start, t_end)`` (end = one step after the last)."""
    on = np.asarray(attack, dtype=float) > 0.5
    if not on.any():
        return []
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    edges = np.diff(np.concatenate([[0], on.astype(int), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return [(float(t[s]), float(t[e - 1]) + dt) for s, e in zip(starts, ends)]


def dynamic_response(
    path: Path,
    title: str,
    refs: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
    traces: Sequence[Trace],
) -> dict[str, list[str]]:
    """True output ``y`` per scenario panel against ``r``, attack window shaded.

    Args:
        path: the PNG.
        title: figure title.
        refs: ``{scenario: (t, r, attack)}``, one panel each, in this order.
        traces: the controllers.

    Returns:
        ``{scenario: [labels drawn in that panel]}``.
    """
    scen = list(refs)
    ncols = 1 if len(scen) == 1 else 2
    nrows = -(-len(scen) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(6.2 * ncols, 2.6 * nrows + 1.0), squeeze=False)
    drawn: dict[str, list[str]] = {}
    n_rl = 0
    styles: dict[str, dict] = {}
    for tr in traces:
        if tr.kind == "rl":
            styles[tr.label] = {"color": RL_COLORS[n_rl % len(RL_COLORS)], "ls": "-", "lw": 1.8}
            n_rl += 1
        else:
            styles[tr.label] = {**baseline_style(tr.kind), "lw": 1.1}
    for i, sc in enumerate(scen):
        ax = axes[i // ncols][i % ncols]
        t, r, attack = refs[sc]
        for j, (a, b) in enumerate(_attack_spans(t, attack)):
            ax.axvspan(a, b, color="tab:red", alpha=0.12, lw=0, label="attack" if j == 0 else None)
        ax.plot(t, r, "k--", lw=1.0, label="r")
        drawn[sc] = []
        for tr in traces:
            if sc in tr.data:
                ty, y = tr.data[sc]
                ax.plot(ty, y, label=tr.label, **styles[tr.label])
                drawn[sc].append(tr.label)
        ax.set_title(f"scenario {sc}", fontsize=9)
        ax.set_ylabel("y (true)")
        ax.grid(alpha=0.3)
    spare = [axes[j // ncols][j % ncols] for j in range(len(scen), nrows * ncols)]
    for ax in spare:
        ax.axis("off")
    for j in range(ncols):  # x label on the lowest drawn panel of every column
        col = [i for i in range(len(scen)) if i % ncols == j]
        if col:
            axes[col[-1] // ncols][j].set_xlabel("t [s]")
    handles, labels = {}, []
    for ax in axes.flat:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in handles:
                handles[lab] = h
                labels.append(lab)
    hs = [handles[k] for k in labels]
    if spare:
        spare[0].legend(hs, labels, loc="center", fontsize=8, frameon=False)
        bottom = 0.0
    else:
        fig.legend(hs, labels, loc="lower center", ncol=4, fontsize=8)
        bottom = 0.04 + 0.025 * (-(-len(labels) // 4))
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, bottom, 1, 0.97))
    save_png(fig, path)
    plt.close(fig)
    return drawn


def error_bars(
    path: Path,
    title: str,
    labels: Sequence[str],
    means: Sequence[float],
    std_samples: Sequence[float],
    std_seeds: Sequence[float],
    trained: Sequence[bool],
) -> int:
    """Horizontal bars of mean |e| per configuration with two kinds of whiskers.

    Thin whiskers: ± std over all samples; thick dark whiskers: ± std across seeds.
    Returns the number of bars.
    """
    n = len(labels)
    y = np.arange(n)[::-1]
    fig, ax = plt.subplots(figsize=(7.5, 0.32 * n + 1.6))
    colors = ["tab:blue" if t else "tab:gray" for t in trained]
    ax.barh(y, means, color=colors, alpha=0.75, height=0.7)
    ax.errorbar(
        means, y + 0.15, xerr=std_samples, fmt="none", ecolor="0.35", elinewidth=0.9, capsize=3
    )
    ax.errorbar(means, y - 0.15, xerr=std_seeds, fmt="none", ecolor="k", elinewidth=2.5, capsize=0)
    ax.set_yticks(y)
    ax.set_yticklabels(labels, fontsize=8)
    ax.set_xlabel("mean |e|,  e = r − y (true output)")
    ax.set_xlim(left=0.0)
    ax.grid(axis="x", alpha=0.3)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    save_png(fig, path)
    plt.close(fig)
    return n


def training_curves(
    path: Path,
    title: str,
    panels: Mapping[str, Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]],
) -> dict[str, list[str]]:
    """One panel per curve name; per series the mean line and a shaded (lo, hi) band.

    Args:
        path: the PNG.
        title: figure title.
        panels: ``{curve name: {series name: (frames, mean, lo, hi)}}``.

    Returns:
        ``{curve name: [series drawn]}``.
    """
    names = list(panels)
    ncols = min(3, max(1, len(names)))
    nrows = -(-len(names) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.6 * ncols, 2.9 * nrows + 0.6), squeeze=False)
    drawn: dict[str, list[str]] = {}
    for i, name in enumerate(names):
        ax = axes[i // ncols][i % ncols]
        drawn[name] = []
        for j, (series, (f, m, lo, hi)) in enumerate(panels[name].items()):
            c = _color(series, j)
            ax.fill_between(f, lo, hi, color=c, alpha=0.18, lw=0)
            ax.plot(f, m, color=c, lw=1.4, label=series)
            drawn[name].append(series)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("frames")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for j in range(len(names), nrows * ncols):
        axes[j // ncols][j % ncols].axis("off")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_png(fig, path)
    plt.close(fig)
    return drawn


# --------------------------------------------------------------------------- report figures


def _title_controller(c: str, algo: str) -> str:
    return {"pid": "RL-PID", "mpc": "RL-MPC"}.get(c, f"RL-{c}") + f", {algo.upper()}"


def radars(out: Path, configs: Sequence[Configuration], tab: Table, res: ReportResult) -> None:
    norm = normalise(tab)
    groups: dict[tuple[str, str], list[Configuration]] = {}
    for c in configs:
        if c.trained:
            groups.setdefault((c.controller, c.algo), []).append(c)
    for (ctrl, algo), cs in groups.items():
        series = {c.reward or "?": [norm[c.label][k] for k in RADAR_KPIS] for c in cs}
        info = radar(
            out / f"radar_{ctrl}_{algo}.png",
            f"{_title_controller(ctrl, algo)} — KPIs of scenario all (mean over seeds)\n"
            "each axis min–max normalised over the sweep, outward = better",
            [kpi_label(k) for k in RADAR_KPIS],
            series,
        )
        res.radars[f"{ctrl}_{algo}"] = info
        res.files.append(info.path)


def dynamic_figure(out: Path, configs: Sequence[Configuration], res: ReportResult) -> None:
    by_label = {c.label: c for c in configs}
    picks = [(lab, "rl") for lab in (res.best_rl_mpc, res.best_rl_pid) if lab]
    picks += [(f"{b}/none", b) for b in baselines() if f"{b}/none" in by_label]
    traces, refs = [], {}
    for label, kind in picks:
        job = next((j for j in by_label[label].jobs if j.traj), None)
        if job is None:
            continue
        name = f"{label} (seed {job.seed})"
        traces.append(Trace(name, kind, {sc: (d["t"], d["y"]) for sc, d in job.traj.items()}))
        for sc, d in job.traj.items():
            refs.setdefault(sc, (d["t"], d["r"], d["attack"]))
    if not traces:
        res.notes.append("dynamic_response.png not drawn: no eval/trajectories.csv to plot")
        return
    known = scenarios()
    order = [s for s in known if s in refs] + [s for s in refs if s not in known]
    path = out / "dynamic_response.png"
    dynamic_response(
        path,
        "Dynamic response under attack: true output y, episode 0, lowest seed "
        "(best RL-MPC / RL-PID by mean MSE vs baselines)",
        {sc: refs[sc] for sc in order},
        traces,
    )
    res.files.append(path)


def error_figure(out: Path, configs: Sequence[Configuration], errs: Mapping, res: ReportResult):
    if not errs:
        res.notes.append("error_bars.png not drawn: no eval/trajectories.csv")
        return
    labels = list(errs)
    trained = {c.label: c.trained for c in configs}
    path = out / "error_bars.png"
    error_bars(
        path,
        "mean |e| per configuration (all scenarios, episodes, steps)\n"
        "thin whiskers: ± std over all samples (seeds pooled); "
        "thick: ± std across seeds of the per-seed mean |e|",
        labels,
        [errs[lab][0] for lab in labels],
        [errs[lab][1] for lab in labels],
        [errs[lab][2] for lab in labels],
        [trained[lab] for lab in labels],
    )
    res.files.append(path)


def training_figures(out: Path, configs: Sequence[Configuration], res: ReportResult) -> None:
    groups: dict[tuple[str, str], dict] = {}
    for c in configs:
        if not c.trained:
            continue
        names = dict.fromkeys(n for j in c.jobs for n in j.curves)
        for name in names:
            band = curve_band([j.curves[name] for j in c.jobs if name in j.curves])
            if band is not None:
                panel = groups.setdefault((c.controller, c.algo), {}).setdefault(name, {})
                panel[c.reward or "?"] = band
    for (ctrl, algo), panels in groups.items():
        path = out / f"training_curves_{ctrl}_{algo}.png"
        training_curves(
            path,
            f"{_title_controller(ctrl, algo)} — training curves: mean over seeds, "
            "band = min–max over seeds",
            dict(sorted(panels.items())),
        )
        res.files.append(path)
    if any(c.trained for c in configs) and not groups:
        res.notes.append("no training curves: no train/curves.csv in the trained jobs")
