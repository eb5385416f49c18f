"""The report's data types and orderings, below both report modules.

:mod:`cps_bench.report.build` (reading a sweep, statistics, tables) and
:mod:`cps_bench.report.plots` (figures) both import from here; neither imports the other
for its types. The orderings and styles read the registries.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cps_bench.config.registry import ALGOS, ATTACKS, CONTROLLERS, REGISTRIES, REWARDS
from cps_bench.config.scenarios import HELDOUT
from cps_bench.evaluation.kpi import KPI_DIRECTION
from cps_bench.report.stats import N_BOOT


def order_of(group: str) -> tuple[str, ...]:
    """The report's order of the options of ``group`` (the registry's; trained algorithms first).

    A controller's registered ``variants`` (e.g. ``pid_simc``, the PID with SIMC gains)
    follow it.
    """
    if group == "controller":
        return baselines()
    if group == "algo":
        return ALGOS.names(trains=True) + ALGOS.names(trains=False)
    if group == "reward":
        return (*REWARDS.names(), "")  # "" = a baseline's (no reward)
    return REGISTRIES[group].names()


def scenarios() -> tuple[str, ...]:
    """Scenario order: the in-distribution attacks (the registry's), then the held-out ones."""
    known = (*ATTACKS.names(heldout=False), *HELDOUT)
    return (*known, *(n for n in ATTACKS.names() if n not in known))


def baselines() -> tuple[str, ...]:
    """Baseline controllers in report order, each followed by its variants."""
    out: list[str] = []
    for entry in CONTROLLERS.entries():
        out += [entry.name, *entry.meta.get("variants", {})]
    return tuple(out)


HELDOUT_ROW = "all_heldout"
"""The ``kpis.csv`` row with the mean over the held-out scenarios (``all`` = in-distribution)."""

LABELS = {
    "mse": "MSE",
    "iae": "IAE",
    "du": "ΔU",
    "adc": "AdC literal",
    "adc_ratio": "AdC",
    "mam": "MaM",
    "mam_mean": "MaM mean",
    "rei": "ReI",
    "t_rec_s": "t_rec [s]",
    "recovered": "recovered",
    "step_time_max_ms": "Ω_max [ms]",
    "step_time_mean_ms": "Ω_mean [ms]",
    "step_time_p99_ms": "Ω_p99 [ms]",
    "train_time_s": "T_train [s]",
    "train_cpu_s": "CPU_train [s]",
    "cpu_pct": "CPU %",
    "mpc_fallbacks": "MPC fallbacks",
}


def kpi_label(key: str) -> str:
    """Display name with the direction arrow, e.g. ``"MSE ↓"``, ``"ReI ↑"``."""
    arrow = {"min": " ↓", "max": " ↑"}.get(KPI_DIRECTION.get(key, ""), "")
    return LABELS.get(key, key) + arrow


# --------------------------------------------------------------------------- reading


@dataclass
class Job:
    """One job directory of the sweep (what the report needs of it)."""

    path: Path
    controller: str
    algo: str
    reward: str  # "" for a baseline
    seed: int
    kpis: dict[str, dict[str, float]]  # scenario -> kpi -> value
    traj: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)  # first episode
    abs_e: tuple[int, float, float] | None = None  # n, sum |e|, sum e^2 over all samples
    curves: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)

    @property
    def label(self) -> str:
        return config_label(self.controller, self.algo, self.reward)


def config_label(controller: str, algo: str, reward: str = "") -> str:
    """``controller/algo/reward`` for trained runs, ``controller/none`` for baselines."""
    return f"{controller}/{algo}" if algo == "none" else f"{controller}/{algo}/{reward}"


def order_rank(name: str, group: str) -> tuple[int, str]:
    """Sort key of option ``name`` of ``group`` in the report (unknown names last)."""
    order = order_of(group)
    return (order.index(name) if name in order else len(order), name)


@dataclass
class Configuration:
    """The seeds (jobs) of one configuration."""

    controller: str
    algo: str
    reward: str
    jobs: list[Job] = field(default_factory=list)

    @property
    def label(self) -> str:
        return config_label(self.controller, self.algo, self.reward)

    @property
    def trained(self) -> bool:
        return self.algo != "none"

    @property
    def seeds(self) -> list[int]:
        return [j.seed for j in self.jobs]

    def values(self, scenario: str, key: str) -> list[float]:
        """The KPI of every seed (NaN where missing)."""
        return [j.kpis.get(scenario, {}).get(key, math.nan) for j in self.jobs]


@dataclass(frozen=True)
class RadarInfo:
    """What :func:`radar` drew.

    Attributes:
        path: the PNG.
        axis_labels: one per axis, in drawing order.
        series: ``{name: values}``: each KPI's change against the fixed start in %,
            positive = better (:func:`cps_bench.report.stats.relative_to`), before clipping
            to the radial limits (NaN is drawn at the centre).
        n_polygons: polygons (``Line2D``) of the series in the polar axes, one per series.
        reference: the fixed start, drawn as the circle at 0 % (None: not drawn).
        limit: the radial axis spans ``[-limit, +limit]`` %; a value beyond is drawn at the
            edge with a hollow marker (NaN: another scale, no fixed start in the sweep).
    """

    path: Path
    axis_labels: tuple[str, ...]
    series: dict[str, list[float]]
    n_polygons: int
    reference: str | None = None
    limit: float = 100.0


@dataclass(frozen=True)
class ForestPoint:
    """One interval of the forest plot: a row of ``paired.csv`` in % of the reference.

    Attributes:
        config: the trained configuration.
        comparison: ``"fixed start"`` or ``"strongest baseline"``.
        reference: the configuration it is compared with.
        scenario: the scenario row (``all``, ``all_heldout`` or a scenario).
        heldout: whether the scenario is held out (``all_heldout`` included).
        rel_pct: ``rel_diff_pct`` of ``paired.csv``: ``100 * diff_mean / |reference_mean|``.
        lo_pct: ``100 * diff_lo / |reference_mean|``.
        hi_pct: ``100 * diff_hi / |reference_mean|``.
        verdict: ``better`` / ``worse`` / ``undecided`` (``paired.csv``).
    """

    config: str
    comparison: str
    reference: str
    scenario: str
    heldout: bool
    rel_pct: float
    lo_pct: float
    hi_pct: float
    verdict: str


@dataclass(frozen=True)
class ForestInfo:
    """What :func:`cps_bench.report.plots.forest` drew.

    Attributes:
        path: the PNG.
        kpi: the KPI of the intervals (``mse``).
        scenarios: the rows, top to bottom (in-distribution first, then held-out).
        panels: ``{(controller group, comparison): [points drawn]}``; a comparison whose
            reference is the fixed start is drawn once, in the fixed start's panel.
    """

    path: Path
    kpi: str
    scenarios: tuple[str, ...]
    panels: dict[tuple[str, str], list[ForestPoint]]

    @property
    def points(self) -> list[ForestPoint]:
        return [p for pts in self.panels.values() for p in pts]


@dataclass
class ReportResult:
    """What :func:`build_report` read and wrote."""

    out_dir: Path
    files: list[Path]
    n_jobs: int
    skipped: list[tuple[str, str]]  # (job dir relative to the sweep dir, reason): missing
    configurations: list[str]
    best_resilience: str | None
    best_error: str | None
    best_rl_mpc: str | None
    best_rl_pid: str | None
    notes: list[str] = field(default_factory=list)
    radars: dict[str, RadarInfo] = field(default_factory=dict)  # "<controller>_<algo>"
    forest: ForestInfo | None = None  # forest.png: paired.csv's per-scenario rows
    response: object | None = None  # dynamic_response.png: report_plots.ResponseInfo
    training: dict[str, dict] = field(default_factory=dict)  # "<controller>_<algo>" -> panels
    claims: dict[int, str] = field(default_factory=dict)  # claim number -> verdict
    leaking: bool | None = None  # the clock canary's verdict (None: no canary in the sweep)
    n_boot: int = N_BOOT
    rebuilt: list[tuple[str, str]] = field(default_factory=list)  # (job dir, how): from MLflow

    @property
    def missing(self) -> list[tuple[str, str]]:
        """The jobs the report could not read, from their files or their MLflow runs."""
        return self.skipped

    def missing_line(self, shown: int = 3) -> str:
        """One line naming the missing jobs (the first ``shown``, with their reasons)."""
        n = len(self.missing)
        names = "; ".join(f"{d} ({why})" for d, why in self.missing[:shown])
        more = f"; and {n - shown} more (kpis.md lists them)" if n > shown else ""
        return (
            f"{n} job{'s' * (n != 1)} missing from the report: {names}{more}; "
            "--allow-missing accepts it"
        )

    def summary(self) -> str:
        """A few lines for the terminal."""
        lines = [
            f"report: {self.out_dir}",
            f"jobs read: {self.n_jobs}, skipped: {len(self.skipped)}, "
            f"configurations: {len(self.configurations)}",
            f"best by resilience (ReI, MaM): {self.best_resilience}",
            f"best by error (MSE, IAE): {self.best_error}",
            f"best RL-MPC by MSE: {self.best_rl_mpc}; best RL-PID by MSE: {self.best_rl_pid}",
        ]
        lines += [f"rebuilt {d}: {why}" for d, why in self.rebuilt]
        lines += [f"skipped {d}: {why}" for d, why in self.skipped]
        if self.claims:
            lines.append("paper claims: " + ", ".join(f"({n}) {v}" for n, v in self.claims.items()))
        if self.leaking is not None:
            lines.append(
                "clock canary: " + ("LEAKING TIMING" if self.leaking else "no timing leak")
            )
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)
