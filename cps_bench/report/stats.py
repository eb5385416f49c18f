"""Statistics of the sweep report: bootstrap CIs, min–max normalisation, ranks, curve bands.

Pure numpy on ``Table`` = ``{configuration label: {kpi: value}}``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from cps_bench.evaluation.kpi import KPI_COLUMNS, KPI_DIRECTION, RADAR_KPIS

N_BOOT = 2000

Table = dict[str, dict[str, float]]
"""``{configuration label: {kpi: value}}`` — the report's data-frame substitute."""
CI_LEVEL = 0.95
BOOT_SEED = 0


def _finite(values: Iterable[float]) -> np.ndarray:
    x = np.asarray(list(values), dtype=float)
    return x[np.isfinite(x)]


def _nanmean(values: Iterable[float]) -> float:
    x = _finite(values)
    return float(x.mean()) if x.size else math.nan


def bootstrap_ci(
    values: Iterable[float], n_boot: int = N_BOOT, level: float = CI_LEVEL, seed: int = BOOT_SEED
) -> tuple[float, float, float]:
    """Mean and percentile-bootstrap CI of the mean: ``(mean, lo, hi)``.

    Non-finite values are dropped; none left gives NaNs; one value gives ``(v, v, v)``. The RNG
    is seeded per call, so a CI does not depend on what was computed before. The bounds are
    clipped to ``[min, max]`` of the values (guards against rounding).
    """
    x = _finite(values)
    if x.size == 0:
        return math.nan, math.nan, math.nan
    mean = float(x.mean())
    if x.size == 1 or np.all(x == x[0]):
        return mean, mean, mean
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, size=(n_boot, x.size))].mean(axis=1)
    q = 100.0 * (1.0 - level) / 2.0
    lo, hi = np.percentile(means, [q, 100.0 - q])
    return mean, float(np.clip(lo, x.min(), x.max())), float(np.clip(hi, x.min(), x.max()))


def normalise(table: Mapping[str, Mapping[str, float]], kpis: Sequence[str] = RADAR_KPIS) -> Table:
    """Min–max normalise each KPI across the configurations, oriented so that 1 = best.

    ``(v - min) / (max - min)`` for a KPI to maximise, ``(max - v) / (max - min)`` for one to
    minimise (``KPI_DIRECTION``). A constant KPI (max == min) maps to 1; NaN stays NaN, and a
    KPI that is NaN everywhere is NaN everywhere.
    """
    out: Table = {label: {} for label in table}
    for k in kpis:
        col = {label: float(row.get(k, math.nan)) for label, row in table.items()}
        x = _finite(col.values())
        lo, hi = (float(x.min()), float(x.max())) if x.size else (math.nan, math.nan)
        for label, v in col.items():
            if not math.isfinite(v):
                s = math.nan
            elif hi == lo:
                s = 1.0
            elif KPI_DIRECTION.get(k, "max") == "min":
                s = (hi - v) / (hi - lo)
            else:
                s = (v - lo) / (hi - lo)
            out[label][k] = s
    return out


def relative_to(
    table: Mapping[str, Mapping[str, float]],
    reference: str,
    kpis: Sequence[str] = RADAR_KPIS,
    labels: Sequence[str] | None = None,
) -> Table:
    """Each KPI's change against the row ``reference`` in %, oriented so that positive = better.

    ``100 * (v - f) / |f|`` for a KPI to maximise, ``100 * (f - v) / |f|`` for one to
    minimise (``KPI_DIRECTION``), ``f`` the reference's value: the reference maps to 0. A
    reference of 0 gives 0 for an equal value and ±inf otherwise (e.g. the training time of
    a fixed start); NaN (either side) stays NaN. ``labels``: the rows (default all).
    """
    if reference not in table:
        raise KeyError(f"reference {reference!r} is not a configuration of the table")
    ref = table[reference]
    out: Table = {}
    for label in table if labels is None else labels:
        row = {}
        for k in kpis:
            v, f = float(table[label].get(k, math.nan)), float(ref.get(k, math.nan))
            sign = -1.0 if KPI_DIRECTION.get(k, "max") == "min" else 1.0
            if not (math.isfinite(v) and math.isfinite(f)):
                row[k] = math.nan
            elif f == 0.0:
                row[k] = 0.0 if v == 0.0 else math.copysign(math.inf, sign * v)
            else:
                row[k] = 100.0 * sign * (v - f) / abs(f)
        out[label] = row
    return out


def rank(table: Mapping[str, Mapping[str, float]], kpis: Sequence[str] | None = None) -> dict:
    """Rank per KPI: ``{label: {kpi: rank}}``, 1 = best per ``KPI_DIRECTION``.

    Ties share the best rank (competition ranking: 1, 1, 3); NaN values rank after every finite
    one. KPIs without a direction are not ranked.
    """
    if kpis is None:
        kpis = [k for k in KPI_COLUMNS if k in KPI_DIRECTION]
    out: dict[str, dict[str, int]] = {label: {} for label in table}
    for k in kpis:
        sign = 1.0 if KPI_DIRECTION[k] == "min" else -1.0
        col = {label: float(row.get(k, math.nan)) for label, row in table.items()}
        finite = [sign * v for v in col.values() if math.isfinite(v)]
        for label, v in col.items():
            if math.isfinite(v):
                out[label][k] = 1 + sum(f < sign * v for f in finite)
            else:
                out[label][k] = len(finite) + 1
    return out


def best_by(
    table: Mapping[str, Mapping[str, float]],
    kpis: Sequence[str],
    candidates: Iterable[str] | None = None,
) -> str | None:
    """The candidate with the best mean rank over ``kpis``.

    Ties are broken by the higher mean normalised score, then by label. None if there is no
    candidate or no candidate has a finite value of any of ``kpis``.
    """
    sub = {c: table[c] for c in (table if candidates is None else candidates)}
    if not any(math.isfinite(row.get(k, math.nan)) for row in sub.values() for k in kpis):
        return None
    ranks, norm = rank(sub, kpis), normalise(sub, kpis)

    def score(label: str) -> tuple[float, float, str]:
        mean_rank = float(np.mean([ranks[label][k] for k in kpis]))
        s = _nanmean(norm[label][k] for k in kpis)
        return mean_rank, -(s if math.isfinite(s) else -1.0), label

    return min(sub, key=score)


def curve_band(
    series: Sequence[tuple[np.ndarray, np.ndarray]],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Mean, min and max over seeds of curves ``(frames, values)`` on a common frame grid.

    The grid is the union of the seeds' frames inside the range they all cover (the whole union
    if they do not overlap); every curve is linearly interpolated onto it.
    """
    series = [(np.asarray(f, float), np.asarray(v, float)) for f, v in series if len(f)]
    if not series:
        return None
    lo = max(f[0] for f, _ in series)
    hi = min(f[-1] for f, _ in series)
    grid = np.unique(np.concatenate([f for f, _ in series]))
    if lo <= hi:
        grid = grid[(grid >= lo) & (grid <= hi)]
    y = np.stack([np.interp(grid, f, v) for f, v in series])
    return grid, y.mean(axis=0), y.min(axis=0), y.max(axis=0)


def sig3(x: float, *, sign: bool = False) -> str:
    """``x`` to 3 significant digits for the report's tables (``nan`` when not finite)."""
    if not math.isfinite(x):
        return "nan"
    return f"{x:+.3g}" if sign else f"{x:.3g}"
