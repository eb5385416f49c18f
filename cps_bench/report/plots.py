"""Figures of a sweep report (matplotlib, Agg backend); the data comes from ``cps_bench.report.build``.

The drawing functions (:func:`radar`, :func:`dynamic_response`, :func:`forest`,
:func:`training_curves`) take plain numbers/arrays, write one PNG and return a small description
of what they drew (the forest plot: the very numbers of ``paired.csv`` it draws), so tests can
check the figures without looking at pixels. The ``*_figure(s)``
/ :func:`radars` functions assemble them from the configurations of a sweep, append the files to
the :class:`~cps_bench.report.build.ReportResult` and note what could not be drawn.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from cps_bench.config.registry import CONTROLLERS, REWARDS  # noqa: E402
from cps_bench.config.scenarios import HELDOUT  # noqa: E402
from cps_bench.evaluation.kpi import RADAR_KPIS  # noqa: E402
from cps_bench.records import atomic  # noqa: E402
from cps_bench.report.paired import SCENARIO_KPI, STRONGEST_BASELINE, PairedRow  # noqa: E402
from cps_bench.report.stats import Table, curve_band, normalise, relative_to  # noqa: E402
from cps_bench.report.types import (  # noqa: E402
    HELDOUT_ROW,
    Configuration,
    ForestInfo,
    ForestPoint,
    RadarInfo,
    ReportResult,
    kpi_label,
    scenarios,
)

RL_COLORS = ("tab:blue", "tab:red", "tab:green", "tab:cyan")
DPI = 120


def save_png(fig, path: Path, dpi: int = DPI, **kwargs) -> Path:
    """``fig.savefig`` as PNG, atomically (:mod:`cps_bench.records.atomic`); ``bbox_inches="tight"``."""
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
    default = f"C{i % 10}"  # a reward registered without a colour, or not registered
    return REWARDS[name].meta.get("color", default) if name in REWARDS else default


RADAR_LIMITS = (1.0, 2.0, 5.0, 10.0, 25.0, 50.0)
"""The radial extents (± %) a radar chooses from: the smallest that holds every finite change
of the control KPIs (not :data:`COST_KPIS`); changes beyond it are drawn at the edge."""
COST_KPIS = ("train_time_s", "cpu_pct", "step_time_max_ms")
"""The radar's axes of computing cost: they change by much more than the control KPIs (a
fixed start does not train), so they do not set the radial extent; beyond it, their range is
written under the axis label."""


def radar_limit(values: Sequence[float]) -> float:
    """The smallest of :data:`RADAR_LIMITS` holding every finite ``|value|`` (else the largest)."""
    finite = [abs(v) for v in values if math.isfinite(v)]
    top = max(finite, default=0.0)
    return next((lim for lim in RADAR_LIMITS if top <= lim * (1 + 1e-9)), RADAR_LIMITS[-1])


def _pct(x: float) -> str:
    return ("+∞" if x > 0 else "−∞") if math.isinf(x) else f"{x:+.3g} %".replace("-", "−")


def radar(
    path: Path,
    title: str,
    axis_labels: Sequence[str],
    series: Mapping[str, Sequence[float]],
    reference: str | None = None,
    limit: float | None = None,
    scale: tuple[float, float] | None = None,
) -> RadarInfo:
    """One closed polygon per series over ``axis_labels``: changes in %, outward = better.

    Args:
        path: the PNG.
        title: figure title.
        axis_labels: one per axis.
        series: ``{name: values}``, each KPI's change against ``reference`` in %
            (:func:`cps_bench.report.stats.relative_to`).
        reference: the fixed start's label, drawn as the dashed black circle at 0 %.
        limit: the radial axis spans ``±limit`` % (default :func:`radar_limit` of the
            values); a value beyond it (or infinite) sits on the edge, its marker hollow.
        scale: instead of ``±limit`` %, the radial range of values on another scale (e.g.
            ``(0, 1)``, min–max normalised), ticks without a unit.
    """
    n = len(axis_labels)
    angles = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    lim = radar_limit([v for vals in series.values() for v in vals]) if limit is None else limit
    r_lo, r_hi = scale if scale is not None else (-lim, lim)
    fig = plt.figure(figsize=(8.0, 7.0))
    ax = fig.add_subplot(projection="polar")
    ax.set_theta_offset(np.pi / 2)
    ax.set_theta_direction(-1)
    ring = np.linspace(0.0, 2.0 * np.pi, 200)
    if reference is not None:
        ax.plot(ring, np.zeros_like(ring), color="black", ls="--", lw=1.4,
                label=f"fixed start {reference} (0 %)")  # fmt: skip
    n_polygons = 0
    for i, (name, vals) in enumerate(series.items()):
        v = np.asarray(vals, dtype=float)
        inside = np.nan_to_num(v, nan=r_lo)
        tol = 1e-9 * (r_hi - r_lo)  # a value on the edge (rounding) is not beyond it
        clipped = ~np.isfinite(v) | (inside < r_lo - tol) | (inside > r_hi + tol)
        v = np.clip(np.nan_to_num(v, nan=r_lo, posinf=r_hi, neginf=r_lo), r_lo, r_hi)
        a, vv = np.append(angles, angles[0]), np.append(v, v[0])
        c = _color(name, i)
        ax.plot(a, vv, color=c, lw=1.8, label=name)
        ax.fill(a, vv, color=c, alpha=0.04)
        ax.plot(angles[~clipped], v[~clipped], "o", color=c, ms=4)
        ax.plot(angles[clipped], v[clipped], "o", mfc="white", mec=c, ms=6, mew=1.5)
        n_polygons += 1
    labels = list(axis_labels)
    if scale is None:  # the range of the values beyond the edge, under the axis label
        for k in range(n):
            col = np.asarray([vals[k] for vals in series.values()], dtype=float)
            out = col[~np.isnan(col) & (np.abs(col) > lim * (1 + 1e-9))]
            if out.size:
                lo, hi = (_pct(x) for x in (out.min(), out.max()))
                labels[k] += f"\n({lo})" if lo == hi else f"\n({lo} … {hi})"
    ax.set_xticks(angles)
    ax.set_xticklabels(labels, fontsize=8.5)
    ax.set_ylim(r_lo, r_hi + 0.02 * (r_hi - r_lo))
    ticks = list(np.linspace(r_lo, r_hi, 5))
    ax.set_yticks(ticks)
    fmt = (lambda t: f"{t:+g} %" if t else "0") if scale is None else (lambda t: f"{t:g}")
    ax.set_yticklabels([fmt(t) for t in ticks], fontsize=7, color="0.35")
    ax.set_rlabel_position(180 / n)
    ax.legend(loc="lower left", bbox_to_anchor=(0.95, -0.12), title="reward", fontsize=8)
    ax.set_title(title, fontsize=10, pad=30)
    fig.tight_layout()
    save_png(fig, path)
    plt.close(fig)
    return RadarInfo(
        path=path,
        axis_labels=tuple(axis_labels),
        series={k: [float(x) for x in v] for k, v in series.items()},
        n_polygons=n_polygons,
        reference=reference,
        limit=lim if scale is None else math.nan,
    )


@dataclass(frozen=True)
class Trace:
    """One controller's output in :func:`dynamic_response`.

    Attributes:
        label: legend entry.
        kind: ``"rl"`` (solid, drawn on top) or the baseline's controller name (its
            registered style).
        data: ``{scenario: (t, y)}``.
        start: the label of the trace this one is compared with in the lower panel of every
            scenario (``y - y_start``; the RL configuration's fixed start, same seed).
    """

    label: str
    kind: str
    data: dict[str, tuple[np.ndarray, np.ndarray]]
    start: str | None = None


@dataclass(frozen=True)
class ResponseInfo:
    """What :func:`dynamic_response` drew.

    Attributes:
        drawn: ``{scenario: [trace labels drawn in its upper panel]}``.
        diffs: ``{scenario: [trace labels whose difference to their start is drawn]}``.
        styles: ``{label: matplotlib line keywords}``, the reference under
            :data:`REFERENCE_LABEL`; every ``(color, ls)`` pair differs.
    """

    drawn: dict[str, list[str]]
    diffs: dict[str, list[str]]
    styles: dict[str, dict]


REFERENCE_LABEL = "reference r"
REFERENCE_STYLE = {"color": "0.72", "ls": "-", "lw": 3.2, "alpha": 0.9, "zorder": 1}
"""The reference: a wide pale band under the controllers (no controller is drawn so)."""
_SPARE_COLORS = ("tab:purple", "tab:olive", "tab:pink", "tab:cyan", "tab:orange", "tab:green")
_SPARE_LS = ("-", "--", "-.", ":", (0, (5, 1, 1, 1)), (0, (1, 1)), (0, (3, 1, 1, 1, 1, 1)))


def _ls_key(ls) -> str:
    return repr(ls)


def response_styles(traces: Sequence[Trace]) -> dict[str, dict]:
    """Line keywords of the reference and every trace, no two alike in colour and line style.

    RL traces: :data:`RL_COLORS`, solid, drawn on top; baselines: their registered style
    (:func:`baseline_style`), another colour (then line style) where two would coincide or
    one would look like the reference.
    """
    styles = {REFERENCE_LABEL: dict(REFERENCE_STYLE)}
    used_colors = {REFERENCE_STYLE["color"]}
    used_pairs = {(REFERENCE_STYLE["color"], _ls_key(REFERENCE_STYLE["ls"]))}
    n_rl = 0
    for tr in traces:
        if tr.kind == "rl":
            st = {"color": RL_COLORS[n_rl % len(RL_COLORS)], "ls": "-", "lw": 1.7, "zorder": 4}
            n_rl += 1
        else:
            st = {**baseline_style(tr.kind), "lw": 1.2, "zorder": 3}
        color, ls = st.get("color", "C0"), st.get("ls", "-")
        if color in used_colors:
            color = next((c for c in _SPARE_COLORS if c not in used_colors), color)
        if (color, _ls_key(ls)) in used_pairs:
            ls = next(x for x in _SPARE_LS if (color, _ls_key(x)) not in used_pairs)
        st.update(color=color, ls=ls)
        used_colors.add(color)
        used_pairs.add((color, _ls_key(ls)))
        styles[tr.label] = st
    return styles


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
) -> ResponseInfo:
    """True output ``y`` per scenario against ``r``, attack window shaded; below each
    scenario, ``y - y_start`` of every trace with a ``start`` (the change learning made).

    Args:
        path: the PNG.
        title: figure title.
        refs: ``{scenario: (t, r, attack)}``, one panel pair each, in this order.
        traces: the controllers (baselines first: the RL traces are drawn over them).
    """
    scen = list(refs)
    by_label = {tr.label: tr for tr in traces}
    with_diff = any(tr.start in by_label for tr in traces)
    ncols = 1 if len(scen) == 1 else 2
    nrows = -(-len(scen) // ncols)
    height = (3.4 if with_diff else 2.6) * nrows + 1.2
    fig = plt.figure(figsize=(6.4 * ncols, height))
    handles_rows = -(-(len(traces) + 2) // 4)  # legend rows: reference, attack, traces
    bottom = (0.75 + 0.2 * handles_rows) / height
    outer = fig.add_gridspec(
        nrows, ncols, left=0.6 / (6.4 * ncols), right=0.985, top=1 - 0.75 / height,
        bottom=bottom, hspace=0.3 if with_diff else 0.4, wspace=0.2,
    )  # fmt: skip
    styles = response_styles(traces)
    drawn: dict[str, list[str]] = {}
    diffs: dict[str, list[str]] = {}
    last_ax: dict[int, object] = {}
    for i, sc in enumerate(scen):
        col = i % ncols
        cell = outer[i // ncols, col]
        inner = cell.subgridspec(2, 1, height_ratios=[2.6, 1.0], hspace=0.08) if with_diff else None
        ax = fig.add_subplot(inner[0] if with_diff else cell)
        t, r, attack = refs[sc]
        spans = _attack_spans(t, attack)
        for j, (a, b) in enumerate(spans):
            ax.axvspan(a, b, color="tab:red", alpha=0.10, lw=0, label="attack" if j == 0 else None)
        ax.plot(t, r, label=REFERENCE_LABEL, **styles[REFERENCE_LABEL])
        drawn[sc] = []
        for tr in traces:
            if sc in tr.data:
                ty, y = tr.data[sc]
                ax.plot(ty, y, label=tr.label, **styles[tr.label])
                drawn[sc].append(tr.label)
        ax.set_title(f"scenario {sc}", fontsize=9)
        ax.set_ylabel("y (true)")
        ax.grid(alpha=0.3)
        last_ax[col] = ax
        if with_diff:
            ax.tick_params(labelbottom=False)
            dx = fig.add_subplot(inner[1], sharex=ax)
            for a, b in spans:
                dx.axvspan(a, b, color="tab:red", alpha=0.10, lw=0)
            dx.axhline(0.0, color="black", lw=0.8)
            diffs[sc] = []
            for tr in traces:
                start = by_label.get(tr.start) if tr.start else None
                if start is None or sc not in tr.data or sc not in start.data:
                    continue
                (ty, y), (ts, ys) = tr.data[sc], start.data[sc]
                if len(ty) != len(ts) or not np.allclose(ty, ts):
                    continue
                st = {k: v for k, v in styles[tr.label].items() if k != "zorder"}
                dx.plot(ty, y - ys, **st)
                diffs[sc].append(tr.label)
            dx.set_ylabel("Δy vs\nfixed start", fontsize=8)
            dx.grid(alpha=0.3)
            last_ax[col] = dx
    for ax in last_ax.values():
        ax.set_xlabel("t [s]")
        ax.tick_params(labelbottom=True)
    handles, labels = {}, []
    for ax in fig.axes:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in handles:
                handles[lab] = h
                labels.append(lab)
    ncol = min(4, max(1, len(labels)))
    fig.legend([handles[k] for k in labels], labels, loc="lower center", ncol=ncol, fontsize=8)
    fig.suptitle(title, fontsize=10, y=1 - 0.12 / height, va="top")
    save_png(fig, path)
    plt.close(fig)
    return ResponseInfo(drawn, diffs, styles)


def _heldout(scenario: str) -> bool:
    return scenario == HELDOUT_ROW or scenario in HELDOUT


def forest_points(rows: Sequence[PairedRow], kpi: str = SCENARIO_KPI) -> list[ForestPoint]:
    """The intervals of the forest plot: the rows of ``paired.csv`` of ``kpi`` (every
    scenario row) against the fixed start and the strongest baseline, in % of the reference.

    The point is ``rel_diff_pct`` of the row; the bounds are ``diff_lo``, ``diff_hi`` in
    the same unit (``100 / |reference_mean|``); rows without paired seeds are left out.
    """
    out = []
    for r in rows:
        sc, _, key = r.metric.rpartition(".")
        if key != kpi or r.comparison not in FOREST_COMPARISONS or r.diff.n == 0:
            continue
        ref = abs(r.diff.reference_mean)
        if not ref or not math.isfinite(ref):
            continue
        rel = r.csv_row()["rel_diff_pct"]
        out.append(
            ForestPoint(
                r.config,
                r.comparison,
                r.reference,
                sc,
                _heldout(sc),
                float(rel),
                100.0 * r.diff.lo / ref,
                100.0 * r.diff.hi / ref,
                r.verdict,
            )
        )
    return out


FOREST_COMPARISONS = ("fixed start", "strongest baseline")
"""The comparisons of the forest plot's panel rows (``paired.csv``'s ``comparison``)."""


def _scenario_label(sc: str) -> str:
    return {"all": "all, in-distribution", HELDOUT_ROW: "all, held-out"}.get(sc, sc)


def forest(
    path: Path,
    title: str,
    points: Sequence[ForestPoint],
    groups: Mapping[str, Sequence[str]],
    kpi: str = SCENARIO_KPI,
) -> ForestInfo:
    """Paired relative change with its CI per scenario: one panel per (group, comparison).

    Args:
        path: the PNG.
        title: figure title.
        points: :func:`forest_points`.
        groups: ``{panel column title: [configurations]}`` (one column per trained
            (controller, algo)); each configuration's interval is offset within its row.
        kpi: the KPI (for the axis label).

    Rows: ``all`` and the in-distribution scenarios, then ``all_heldout`` and the held-out
    ones, top to bottom; filled marker: the CI excludes 0 (better / worse), hollow: undecided.
    A strongest baseline that is the fixed start (RL-MPC's) is not drawn twice: its panel
    names the one above (the same rows of ``paired.csv``, the same numbers).
    """
    order = scenarios()
    found = dict.fromkeys(p.scenario for p in points)
    key = {sc: (_heldout(sc), sc not in ("all", HELDOUT_ROW), order.index(sc) if sc in order
                else len(order), sc) for sc in found}  # fmt: skip
    rows = sorted(found, key=key.__getitem__)
    y_of = {sc: i for i, sc in enumerate(rows)}
    cols = list(groups)
    starts = {p.config: p.reference for p in points if p.comparison == "fixed start"}

    def panel(comp: str, col: str) -> list[ForestPoint]:
        """The points of a panel; none when the panel above holds them (the fixed start)."""
        pts = [p for p in points if p.comparison == comp and p.config in groups[col]]
        if comp != "fixed start" and all(starts.get(p.config) == p.reference for p in pts):
            return []
        return pts

    comps = [c for c in FOREST_COMPARISONS if any(panel(c, col) for col in cols)]
    n_r, n_c = max(1, len(comps)), max(1, len(cols))
    panel_h, gap_h, top_h, bottom_h = 0.3 * max(1, len(rows)) + 0.2, 0.95, 0.95, 1.0
    width = 3.6 * n_c + 1.7
    total = n_r * panel_h + (n_r - 1) * gap_h + top_h + bottom_h
    fig, axes = plt.subplots(n_r, n_c, figsize=(width, total), squeeze=False, sharey=True)
    fig.subplots_adjust(
        left=1.45 / width,
        right=1 - 0.2 / width,
        top=1 - top_h / total,
        bottom=bottom_h / total,
        hspace=gap_h / panel_h,
        wspace=0.3 / 3.6,
    )
    markers: dict[str, tuple[str, int]] = {}
    panels: dict[tuple[str, str], list[ForestPoint]] = {}
    for ci, comp in enumerate(comps):
        for gi, col in enumerate(cols):
            ax = axes[ci][gi]
            members = list(groups[col])
            pts = panel(comp, col)
            if not pts:  # nothing to compare with, or the panel above again
                above = sorted({p.reference for p in points
                                if p.comparison == comp and p.config in members})  # fmt: skip
                why = (
                    f"the {comp} is the fixed start\n{', '.join(above)}: the panel above"
                    if above
                    else f"no {comp} in the sweep"
                )
                ax.text(0.5, 0.5, why, transform=ax.transAxes, ha="center", va="center",
                        fontsize=9, color="0.3")  # fmt: skip
                ax.set_title(f"{col}\nvs {comp}", fontsize=9)
                ax.tick_params(axis="both", bottom=False, labelbottom=False, left=False)
                for spine in ax.spines.values():
                    spine.set_visible(False)
                continue
            panels[(col, comp)] = pts
            refs = sorted({p.reference for p in pts})
            n = max(1, len(members))
            for p in pts:
                j = members.index(p.config)
                y = y_of[p.scenario] + (j - (n - 1) / 2) * min(0.18, 0.8 / n)
                reward = p.config.rsplit("/", 1)[-1]
                c = _color(reward, j)
                markers.setdefault(reward, (c, j))
                decided = p.verdict in ("better", "worse")
                ax.plot([p.lo_pct, p.hi_pct], [y, y], color=c, lw=1.4)
                ax.plot(p.rel_pct, y, "o", ms=4.5, color=c, mfc=c if decided else "white",
                        mew=1.2)  # fmt: skip
            ax.axvline(0.0, color="black", lw=0.9)
            split = [i for i, sc in enumerate(rows) if _heldout(sc)]
            if split and split[0] > 0:
                ax.axhline(split[0] - 0.5, color="0.3", lw=0.8, ls="--")
            for sc in ("all", HELDOUT_ROW):
                if sc in y_of:
                    ax.axhspan(y_of[sc] - 0.45, y_of[sc] + 0.45, color="0.92", lw=0, zorder=0)
            ax.set_title(f"{col}\nvs {comp} {', '.join(refs)}", fontsize=9)
            ax.grid(axis="x", alpha=0.3)
            if ci == len(comps) - 1:
                ax.set_xlabel(f"{kpi_label(kpi)} change [%] (← better)", fontsize=8)
    ax0 = axes[0][0]
    ax0.set_yticks(range(len(rows)))
    ax0.set_ylim(len(rows) - 0.5, -0.5)
    for ci in range(n_r):
        axes[ci][0].set_yticklabels([_scenario_label(sc) for sc in rows], fontsize=8)
    if markers:
        handles = [
            plt.Line2D([], [], color=c, marker="o", ms=4.5, lw=1.4) for c, _ in markers.values()
        ]
        fig.legend(handles, list(markers), loc="lower center", title="reward", ncol=len(markers),
                   fontsize=8, title_fontsize=8, bbox_to_anchor=(0.5, 0.05 / total))  # fmt: skip
    fig.suptitle(title, fontsize=10, y=1 - 0.1 / total, va="top")
    save_png(fig, path)
    plt.close(fig)
    return ForestInfo(path=path, kpi=kpi, scenarios=tuple(rows), panels=panels)


TRAINING_CURVES: dict[str, tuple[str, str]] = {
    "train/episode_return": ("Return of the training episodes", "return per episode"),
    "train/mse": ("Tracking error of the training steps", "mean (r − y)², y true"),
}
"""The curves of ``training_curves_*.png``: ``{curve name: (panel title, y label)}``; the
other ``train/*`` curves (losses, learning rate, frames per second) stay in MLflow."""


def training_curves(
    path: Path,
    title: str,
    panels: Mapping[str, Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]],
) -> dict[str, tuple[str, list[str]]]:
    """One panel per curve name; per series the mean line and a shaded (lo, hi) band.

    Args:
        path: the PNG.
        title: figure title.
        panels: ``{curve name: {series name: (frames, mean, lo, hi)}}``; a name of
            :data:`TRAINING_CURVES` is titled in words.

    Returns:
        ``{curve name: (panel title, [series drawn])}``.
    """
    names = list(panels)
    ncols = min(3, max(1, len(names)))
    nrows = -(-len(names) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.0 * ncols, 3.1 * nrows + 0.7), squeeze=False)
    drawn: dict[str, tuple[str, list[str]]] = {}
    for i, name in enumerate(names):
        ax = axes[i // ncols][i % ncols]
        head, ylabel = TRAINING_CURVES.get(name, (name, ""))
        drawn[name] = (head, [])
        for j, (series, (f, m, lo, hi)) in enumerate(panels[name].items()):
            c = _color(series, j)
            ax.fill_between(f, lo, hi, color=c, alpha=0.18, lw=0)
            ax.plot(f, m, color=c, lw=1.4, label=series)
            drawn[name][1].append(series)
        ax.set_title(head, fontsize=9)
        ax.set_ylabel(ylabel, fontsize=8)
        ax.set_xlabel("environment steps (frames)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, title="reward", title_fontsize=7, loc="best")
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
    """One radar per trained (controller, algo): each KPI's change against the fixed start."""
    groups: dict[tuple[str, str], list[Configuration]] = {}
    for c in configs:
        if c.trained:
            groups.setdefault((c.controller, c.algo), []).append(c)
    for (ctrl, algo), cs in groups.items():
        start = f"{ctrl}/none"
        if start in tab:
            rel = relative_to(tab, start, RADAR_KPIS, [c.label for c in cs])
            series = {c.reward or "?": [rel[c.label][k] for k in RADAR_KPIS] for c in cs}
            control = [r[k] for r in rel.values() for k in RADAR_KPIS if k not in COST_KPIS]
            info = radar(
                out / f"radar_{ctrl}_{algo}.png",
                f"{_title_controller(ctrl, algo)}: change of each KPI against the fixed start "
                f"{start}\nscenario all, mean over seeds; outward = better\n"
                "dashed circle: the fixed start (0 %); hollow marker: beyond the edge "
                "(the range beyond it in brackets)",
                [kpi_label(k) for k in RADAR_KPIS],
                series,
                reference=start,
                limit=radar_limit(control),
            )
        else:  # no fixed start in the sweep: min–max over the sweep, 0 = worst, 1 = best
            norm = normalise(tab)
            series = {c.reward or "?": [norm[c.label][k] for k in RADAR_KPIS] for c in cs}
            info = radar(
                out / f"radar_{ctrl}_{algo}.png",
                f"{_title_controller(ctrl, algo)} — KPIs of scenario all (mean over seeds)\n"
                f"no fixed start {start} in the sweep: each axis min–max normalised over "
                "the sweep, outward = better",
                [kpi_label(k) for k in RADAR_KPIS],
                series,
                scale=(0.0, 1.0),
            )
        res.radars[f"{ctrl}_{algo}"] = info
        res.files.append(info.path)


def _seed_with_traj(config: Configuration, other: Configuration | None) -> int | None:
    """The lowest seed with trajectories in ``config`` (and in ``other``, if given)."""
    mine = {j.seed for j in config.jobs if j.traj}
    if other is not None:
        mine &= {j.seed for j in other.jobs if j.traj}
    return min(mine) if mine else None


def _job(config: Configuration, seed: int):
    return next(j for j in config.jobs if j.seed == seed and j.traj)


def _trace(config: Configuration, seed: int, kind: str, start: str | None = None) -> Trace:
    data = {sc: (d["t"], d["y"]) for sc, d in _job(config, seed).traj.items()}
    return Trace(f"{config.label} (seed {seed})", kind, data, start)


def dynamic_figure(out: Path, configs: Sequence[Configuration], res: ReportResult) -> None:
    """The best RL-MPC and RL-PID (by mean MSE), each with its fixed start (the same seed)
    and the strongest baseline of its kind; below each scenario, RL minus fixed start."""
    by_label = {c.label: c for c in configs}
    base: list[Trace] = []
    rl: list[Trace] = []
    seen: set[str] = set()
    refs: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def add_refs(c: Configuration, seed: int) -> None:
        for sc, d in _job(c, seed).traj.items():
            refs.setdefault(sc, (d["t"], d["r"], d["attack"]))

    def add_base(label: str, seed: int | None) -> str | None:
        c = by_label.get(label)
        if c is None:
            return None
        s = seed if seed is not None and seed in {j.seed for j in c.jobs if j.traj} else None
        s = s if s is not None else _seed_with_traj(c, None)
        if s is None:
            return None
        tr = _trace(c, s, c.controller)
        add_refs(c, s)
        if tr.label not in seen:
            seen.add(tr.label)
            base.append(tr)
        return tr.label

    for lab in (res.best_rl_mpc, res.best_rl_pid):
        if not lab:
            continue
        c = by_label[lab]
        start = by_label.get(f"{c.controller}/none")
        seed = _seed_with_traj(c, start) if start is not None else None
        seed = seed if seed is not None else _seed_with_traj(c, None)
        if seed is None:
            continue
        start_label = add_base(f"{c.controller}/none", seed)
        strongest = STRONGEST_BASELINE.get(c.controller)
        if strongest:
            add_base(strongest, seed)
        rl.append(_trace(c, seed, "rl", start_label))
        add_refs(c, seed)
    if not rl:  # only baselines: the fixed PID and MPC and their strongest
        for lab in dict.fromkeys(["pid/none", "mpc/none", *STRONGEST_BASELINE.values()]):
            add_base(lab, None)
    traces = base + rl
    if not traces:
        res.notes.append("dynamic_response.png not drawn: no eval/trajectories.csv to plot")
        return
    known = scenarios()
    order = [s for s in known if s in refs] + [s for s in refs if s not in known]
    path = out / "dynamic_response.png"
    res.response = dynamic_response(
        path,
        "Dynamic response under attack: true output y, episode 0 "
        "(best RL-MPC / RL-PID by mean MSE, their fixed start on the same seed and the "
        "strongest baseline)\nlower panels: RL minus its fixed start",
        {sc: refs[sc] for sc in order},
        traces,
    )
    res.files.append(path)


def forest_figure(out: Path, configs: Sequence[Configuration], rows, res: ReportResult) -> None:
    """``forest.png`` from the paired rows of ``paired.csv`` (:func:`forest_points`)."""
    points = forest_points(rows)
    if not points:
        if any(c.trained for c in configs):
            res.notes.append("forest.png not drawn: no trained configuration with a reference")
        return
    groups: dict[str, list[str]] = {}
    with_points = {p.config for p in points}
    for c in configs:
        if c.trained and c.label in with_points:
            groups.setdefault(_title_controller(c.controller, c.algo), []).append(c.label)
    path = out / "forest.png"
    res.forest = forest(
        path,
        f"Does learning help? Paired change of {kpi_label(SCENARIO_KPI)} per scenario "
        "(mean over seeds, 95 % bootstrap CI; numbers in paired.csv)\n"
        "filled: the CI excludes 0; hollow: undecided; grey rows: means over the scenarios",
        points,
        groups,
    )
    res.files.append(path)


def forest_md(res: ReportResult) -> list[str]:
    """The kpis.md section showing ``forest.png`` (nothing when it was not drawn)."""
    if res.forest is None:
        return []
    return [
        "## Per scenario: change against the fixed start and the strongest baseline",
        "",
        f"![forest plot]({res.forest.path.name})",
        "",
        f"Paired relative change of {kpi_label(res.forest.kpi)} (trained − reference, in % "
        "of the reference's mean over the paired seeds) with its 95 % bootstrap CI, per "
        "in-distribution and held-out scenario; the per-scenario rows of `paired.csv` "
        f"(`metric` `<scenario>.{res.forest.kpi}`).",
        "",
    ]


def training_figures(out: Path, configs: Sequence[Configuration], res: ReportResult) -> None:
    """``training_curves_<controller>_<algo>.png``: the :data:`TRAINING_CURVES` only."""
    groups: dict[tuple[str, str], dict] = {}
    for c in configs:
        if not c.trained:
            continue
        names = [n for n in TRAINING_CURVES if any(n in j.curves for j in c.jobs)]
        for name in names:
            band = curve_band([j.curves[name] for j in c.jobs if name in j.curves])
            if band is not None:
                panel = groups.setdefault((c.controller, c.algo), {}).setdefault(name, {})
                panel[c.reward or "?"] = band
    for (ctrl, algo), panels in groups.items():
        path = out / f"training_curves_{ctrl}_{algo}.png"
        res.training[f"{ctrl}_{algo}"] = training_curves(
            path,
            f"{_title_controller(ctrl, algo)} — training: mean over seeds, "
            "band = min–max over seeds",
            {n: panels[n] for n in TRAINING_CURVES if n in panels},
        )
        res.files.append(path)
    if any(c.trained for c in configs) and not groups:
        res.notes.append(
            "no training curves: no return or tracking-error curve in the trained jobs' "
            "train/curves.csv"
        )
