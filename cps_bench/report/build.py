"""Sweep report: the job directories of a (Hydra multirun) sweep -> figures and KPI tables.

``python -m cps_bench.report <sweep dir> [--out DIR] [--tracking-uri URI --parent-run-id ID]``
or :func:`build_report`. A *job* is any directory below the sweep dir (any depth) holding
``eval/kpis.csv`` (docs/model.md, Outputs); a directory with ``.hydra/config.yaml`` but no ``eval/kpis.csv``
is a crashed job: skipped and listed. A finished job whose files are unreadable is rebuilt
from its FINISHED MLflow run (:mod:`cps_bench.report.rebuild`); one that cannot be is
missing: listed, and the command exits with status 2 unless ``--allow-missing``. A *configuration* is ``controller/algo/reward`` for trained
runs and ``controller/none`` for baselines (``algo=none``; the reward is ignored there; the PID
with ``controller.tuning=simc`` is ``pid_simc/none``); the seeds of a configuration are its
replicates.

Output (default ``<sweep dir>/report/``):

* ``kpis.csv`` — long format, one row per (scenario, configuration); rows grouped by scenario,
  ``all`` first, then the evaluation scenarios. Columns: ``scenario, config, controller, algo,
  reward, n_seeds, seeds`` (``;``-separated), then per KPI ``<kpi>_mean, <kpi>_lo, <kpi>_hi,
  <kpi>_rank``: mean over seeds and the 95 % percentile-bootstrap CI of that mean (2000
  resamples, fixed RNG seed; one seed: ``lo == hi == mean``); the rank is among the
  configurations of the same scenario, 1 = best per ``KPI_DIRECTION`` (ties share the best
  rank, NaN ranks last; empty for a KPI without a direction, e.g. ``mpc_fallbacks``).
  NaN is written ``nan``.
* ``kpis.md`` — summary, the best configurations, KPI table (``all``, mean ± CI half-width),
  ranks, per-scenario means, mean |e|, "does learning help?" and the paper's claims, skipped
  jobs.
* ``paired.csv`` — each trained configuration against its fixed start and the strongest
  baseline of its kind, paired over seeds (:mod:`cps_bench.report.paired`): in-distribution
  and held-out MSE, ReI, then the MSE of every scenario row (the forest plot's numbers).
* ``forest.png`` — the forest plot: per scenario (in-distribution and held-out), the paired
  relative change of MSE of every trained configuration against its fixed start and the
  strongest baseline, with its 95 % CI (the per-scenario rows of ``paired.csv``).
* ``claims.md`` — the paper's claims as holds / does not hold / undecided, with the statistic
  and CI behind each verdict (:mod:`cps_bench.report.claims`).
* ``oracle_gap.csv`` and a "Gap to the oracle" section of ``kpis.md`` when the sweep has the
  oracle (``mpc_oracle/none``): every configuration's paired MSE gap to it per scenario
  (:mod:`cps_bench.report.oracle`).
* ``detection.csv``, ``roc_<detector>.png`` and a "Detection" section of ``kpis.md`` when the
  sweep has runs with a detector: each against its twin without (:mod:`cps_bench.report.detection`).
* ``robustness.csv``, ``robustness_curves.csv``, ``robustness_<scenario>.png`` and a
  "Robustness" section of ``kpis.md`` when the jobs ran a magnitude ladder
  (``eval.magnitudes``): the curves against the magnitude and the magnitude at which MSE
  doubles (:mod:`cps_bench.report.robustness`); the rungs' rows stay out of the other tables.
* ``radar_<controller>_<algo>.png`` (each KPI's change against the fixed start),
  ``training_curves_<controller>_<algo>.png`` (return and tracking error) per trained
  (controller, algo); ``dynamic_response.png`` (the best RL-MPC and RL-PID, their fixed
  starts and the strongest baselines, and RL minus fixed start).
"""

from __future__ import annotations

import argparse
import csv
import logging
import math
import sys
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np
import yaml

from cps_bench.config.scenarios import parse_rung
from cps_bench.evaluation import traj_summary
from cps_bench.evaluation.kpi import KPI_DIRECTION, RADAR_KPIS  # noqa: F401  (re-exported)
from cps_bench.records import atomic, jobs
from cps_bench.report import canary as report_canary
from cps_bench.report import claims as report_claims
from cps_bench.report import detection as report_detection
from cps_bench.report import oracle as report_oracle
from cps_bench.report import paired as report_paired
from cps_bench.report import plots as rp
from cps_bench.report import rebuild as report_rebuild
from cps_bench.report import robustness as report_robustness
from cps_bench.report.stats import (  # noqa: F401  (re-exported: the report's public API)
    BOOT_SEED,
    CI_LEVEL,
    KPI_COLUMNS,
    N_BOOT,
    Table,
    _nanmean,
    best_by,
    bootstrap_ci,
    curve_band,
    normalise,
    rank,
    sig3,
)
from cps_bench.report.types import (  # noqa: F401  (re-exported: the report's public API)
    HELDOUT_ROW,
    LABELS,
    Configuration,
    Job,
    RadarInfo,
    ReportResult,
    baselines,
    config_label,
    kpi_label,
    order_of,
    order_rank,
    scenarios,
)

log = logging.getLogger(__name__)

RESILIENCE_KPIS = ("rei", "mam")
ERROR_KPIS = ("mse", "iae")
OUTPUT_PATTERNS = (
    "kpis.csv",
    "detection.csv",
    "roc_*.png",
    "kpis.md",
    "radar_*.png",
    "training_curves_*.png",
    "dynamic_response.png",
    "forest.png",
    "error_bars.png",  # drawn by former versions: removed from a rebuilt report
    "paired.csv",
    "claims.md",
    "canary.csv",
    "oracle_gap.csv",
    "robustness.csv",
    "robustness_curves.csv",
    "robustness_*.png",
)
"""Files :func:`build_report` writes (and removes from the output folder before writing;
``error_bars.png``, which former versions drew, only removed)."""


def _float(s: object) -> float:
    try:
        return float(s)
    except (TypeError, ValueError):
        return math.nan


def _int(s: object, default: int = 0) -> int:
    x = _float(s)
    return int(x) if math.isfinite(x) else default


def read_kpis(path: Path) -> dict[str, dict[str, float]]:
    """``eval/kpis.csv`` as ``{scenario: {kpi: value}}`` (``all`` computed if missing);
    ``ValueError`` for a row of another length than the header (a file cut short)."""
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    out = {}
    for i, row in enumerate(rows, start=2):
        if None in row or None in row.values():
            raise ValueError(f"line {i} has another number of cells than the header")
        sc = (row.get("scenario") or "").strip()
        if sc:
            out[sc] = {k: _float(v) for k, v in row.items() if k and k != "scenario"}
    if not out:
        raise ValueError("no scenario rows")
    if "all" not in out:
        keys = dict.fromkeys(k for row in out.values() for k in row)
        out["all"] = {k: _nanmean(row.get(k, math.nan) for row in out.values()) for k in keys}
    return out


def read_trajectories(path: Path) -> tuple[dict[str, dict[str, np.ndarray]], tuple | None]:
    """First episode per scenario (``t, r, y, attack``) and ``(n, Σ|e|, Σe²)`` over all rows.

    A sweep's report reads every job's file (the paper study: 110 files of 62,400 rows), so
    the numeric columns are parsed by numpy (:func:`_trajectory_columns`, ~1.8x faster); a
    file it does not take (a missing or non-numeric cell, quotes, a row of another length)
    is read row by row (:func:`_trajectory_rows`). Both give the same result: the same
    floats, the sums accumulated in the same order. A job writes these numbers beside the
    file (:mod:`cps_bench.evaluation.traj_summary`); they are taken from there while the file has the
    bytes they were written for.
    """
    cached = traj_summary.read(path)
    return cached if cached is not None else parse_trajectories(path)


def parse_trajectories(path: Path) -> tuple[dict[str, dict[str, np.ndarray]], tuple | None]:
    """:func:`read_trajectories` from the file itself, without its summary."""
    text = path.read_text()
    try:
        return _trajectory_columns(text)
    except ValueError:
        return _trajectory_rows(path)


_TRAJ_COLUMNS = ("episode", "k", "t", "r", "y", "attack")


def _trajectory_columns(text: str) -> tuple[dict[str, dict[str, np.ndarray]], tuple | None]:
    """:func:`read_trajectories` of a file's text, the numeric columns parsed by
    ``np.loadtxt``; ``ValueError`` where the row-by-row reader is needed: quotes, a row of
    another length than the header, ``scenario`` not the first column, ``episode``, ``t``,
    ``r`` or ``y`` missing, a cell of those columns (or ``k``, ``attack``) not a number."""
    if '"' in text:
        raise ValueError("quoted cells")
    lines = text.splitlines()
    if not lines:
        return {}, None
    header, body = lines[0].split(","), lines[1:]
    if header[0] != "scenario" or any(c not in header for c in ("episode", "t", "r", "y")):
        raise ValueError("not the columns of an eval/trajectories.csv")
    if not body:
        return {}, None
    commas = len(header) - 1
    if any(line.count(",") != commas for line in body):
        raise ValueError("a row of another length than the header")
    used = [c for c in _TRAJ_COLUMNS if c in header]
    idx = [header.index(c) for c in used]
    data = np.loadtxt(body, delimiter=",", usecols=idx, ndmin=2, comments=None)  # "#" is text
    nan = np.full(len(body), math.nan)
    col = {c: data[:, i] for i, c in enumerate(used)}
    r, y, ep = col["r"], col["y"], col["episode"]
    t = np.where(np.isfinite(col["t"]), col["t"], col.get("k", nan))
    attack = col.get("attack", nan)
    ep = np.trunc(np.where(np.isfinite(ep), ep, 0.0))
    names = [line[: line.index(",")] for line in body]
    order = {sc: i for i, sc in enumerate(dict.fromkeys(names))}  # first appearance, as
    code = np.array([order[sc] for sc in names])  # the row reader's dict
    traj = {}
    for sc, i in order.items():
        mask = code == i
        sel = mask & (ep == ep[mask].min())
        traj[sc] = {"t": t[sel], "r": r[sel], "y": y[sel], "attack": attack[sel]}
    ok = np.isfinite(r) & np.isfinite(y)
    e = np.abs(r[ok] - y[ok])
    if not e.size:
        return traj, None
    # np.cumsum adds one element after the other, as the row reader does (np.sum: pairwise)
    return traj, (int(e.size), float(np.cumsum(e)[-1]), float(np.cumsum(e * e)[-1]))


def _trajectory_rows(path: Path) -> tuple[dict[str, dict[str, np.ndarray]], tuple | None]:
    """:func:`read_trajectories` row by row: any cell that is not a number reads as NaN."""
    first: dict[str, tuple[int, dict[str, list[float]]]] = {}
    n, s1, s2 = 0, 0.0, 0.0
    with path.open(newline="") as f:
        for row in csv.DictReader(f):
            r, y = _float(row.get("r")), _float(row.get("y"))
            if math.isfinite(r) and math.isfinite(y):
                e = abs(r - y)
                n, s1, s2 = n + 1, s1 + e, s2 + e * e
            sc, ep = row.get("scenario", ""), _int(row.get("episode"))
            if sc not in first or ep < first[sc][0]:
                first[sc] = (ep, {"t": [], "r": [], "y": [], "attack": []})
            if ep == first[sc][0]:
                t = _float(row.get("t"))
                cols = first[sc][1]
                cols["t"].append(t if math.isfinite(t) else _float(row.get("k")))
                cols["r"].append(r)
                cols["y"].append(y)
                cols["attack"].append(_float(row.get("attack")))
    traj = {sc: {k: np.asarray(v, float) for k, v in d.items()} for sc, (_, d) in first.items()}
    return traj, ((n, s1, s2) if n else None)


def read_curves(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``train/curves.csv`` as ``{name: (frames, values)}`` sorted by frames, NaNs dropped."""
    pts: dict[str, list[tuple[float, float]]] = {}
    with path.open(newline="") as f:
        for row in csv.DictReader(f):
            fr, v = _float(row.get("frames")), _float(row.get("value"))
            if row.get("name") and math.isfinite(fr) and math.isfinite(v):
                pts.setdefault(row["name"], []).append((fr, v))
    out = {}
    for name, p in pts.items():
        a = np.asarray(sorted(p), float)
        out[name] = (a[:, 0], a[:, 1])
    return out


def _cfg_get(cfg: Mapping, dotted: str, default=None):
    node = cfg
    for part in dotted.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return default
        node = node[part]
    return node


def load_job(job_dir: Path, *, kpis_path: Path | None = None, cfg_path: Path | None = None) -> Job:
    """Read one job directory; raises ``ValueError`` naming what is missing or broken.

    ``kpis_path``, ``cfg_path``: other copies of its ``eval/kpis.csv`` and
    ``.hydra/config.yaml`` (a job rebuilt from its MLflow run, :mod:`cps_bench.report.rebuild`).
    """
    kpis_path = kpis_path or job_dir / "eval" / "kpis.csv"
    cfg_path = cfg_path or job_dir / ".hydra" / "config.yaml"
    if not kpis_path.is_file():
        raise ValueError("no eval/kpis.csv (crashed or unfinished)")
    if not cfg_path.is_file():
        raise ValueError("no .hydra/config.yaml")
    try:
        cfg = yaml.safe_load(cfg_path.read_text()) or {}
        kpis = read_kpis(kpis_path)
    except Exception as exc:
        raise ValueError(f"unreadable: {exc}") from exc
    controller = str(_cfg_get(cfg, "controller.name", "") or "")
    algo = str(_cfg_get(cfg, "algo.name", "none") or "none")
    if not controller:
        raise ValueError("controller.name missing in .hydra/config.yaml")
    tuning = str(_cfg_get(cfg, "controller.tuning", "manual") or "manual")
    if tuning != "manual":  # pid_simc, pid_tuned, mpc_tuned, mpc_clock: baselines of their own
        controller = f"{controller}_{tuning}"
    if controller == "mpc" and _cfg_get(cfg, "controller.oracle"):
        controller = "mpc_oracle"  # the oracle (true output and model), a baseline of its own
    detector = str(_cfg_get(cfg, "detector.name", "none") or "none")
    if (
        detector != "none"
    ):  # with a detector: a configuration of its own, "<controller>+cusum-model"
        controller += f"+{detector}-{_cfg_get(cfg, 'detector.response', 'none')}"
    reward = "" if algo == "none" else str(_cfg_get(cfg, "reward.name", "") or "")
    seed = _int(_cfg_get(cfg, "seed", 0))
    job = Job(job_dir, controller, algo, reward, seed, kpis)
    for rel, attr in (("eval/trajectories.csv", "traj"), ("train/curves.csv", "curves")):
        p = job_dir / rel
        if not p.is_file():
            continue
        try:
            if attr == "traj":
                job.traj, job.abs_e = read_trajectories(p)
            else:
                job.curves = read_curves(p)
        except Exception as exc:  # optional file: note and go on
            log.warning("%s: cannot read %s: %s", job_dir, rel, exc)
    return job


def find_job_dirs(sweep_dir: Path, exclude: Path | None = None) -> list[Path]:
    """Directories holding ``eval/kpis.csv`` or ``.hydra/config.yaml``, below ``sweep_dir``."""
    dirs = {p.parent.parent for p in sweep_dir.rglob("kpis.csv") if p.parent.name == "eval"}
    dirs |= {p.parent.parent for p in sweep_dir.rglob("config.yaml") if p.parent.name == ".hydra"}
    dirs -= {d for d in dirs if jobs.members(d)}  # a seed set: its seed dirs are the jobs
    if exclude is not None:
        ex = exclude.resolve()
        dirs = {d for d in dirs if d.resolve() != ex and ex not in d.resolve().parents}
    return sorted(dirs)


# --------------------------------------------------------------------------- configurations


def group_jobs(jobs: Iterable[Job]) -> list[Configuration]:
    """Group jobs into configurations: trained first, then baselines; jobs sorted by seed."""
    configs: dict[str, Configuration] = {}
    for j in jobs:
        configs.setdefault(j.label, Configuration(j.controller, j.algo, j.reward)).jobs.append(j)
    for c in configs.values():
        c.jobs.sort(key=lambda j: (j.seed, str(j.path)))
    return sorted(
        configs.values(),
        key=lambda c: (
            not c.trained,
            order_rank(c.controller, "controller"),
            order_rank(c.algo, "algo"),
            order_rank(c.reward, "reward"),
        ),
    )


def scenarios_of(configs: Sequence[Configuration]) -> list[str]:
    """``all``, ``all_heldout``, then the known scenarios, then any other, as found (not the
    rungs of a magnitude ladder: :mod:`cps_bench.report.robustness`)."""
    found = dict.fromkeys(
        s for c in configs for j in c.jobs for s in j.kpis if parse_rung(s)[1] is None
    )
    known = [s for s in scenarios() if s in found]
    head = ["all", *([HELDOUT_ROW] if HELDOUT_ROW in found else [])]
    return [*head, *known, *(s for s in found if s not in known and s not in head)]


def summarise(
    configs: Sequence[Configuration], n_boot: int = N_BOOT, seed: int = BOOT_SEED
) -> dict[str, dict[str, dict[str, tuple[float, float, float]]]]:
    """``{scenario: {label: {kpi: (mean, lo, hi)}}}`` over seeds (see :func:`bootstrap_ci`)."""
    return {
        sc: {
            c.label: {k: bootstrap_ci(c.values(sc, k), n_boot, seed=seed) for k in KPI_COLUMNS}
            for c in configs
        }
        for sc in scenarios_of(configs)
    }


def mean_table(stats_sc: Mapping[str, Mapping[str, tuple[float, float, float]]]) -> Table:
    """The means of one scenario of :func:`summarise` as a :data:`Table`."""
    return {label: {k: v[0] for k, v in row.items()} for label, row in stats_sc.items()}


def abs_error_stats(configs: Sequence[Configuration]) -> dict[str, tuple[float, float, float]]:
    """``{label: (mean |e|, std over all samples, std across seeds of per-seed mean |e|)}``.

    ``e = r - y`` over all scenarios, episodes and steps of ``eval/trajectories.csv``; the
    sample std pools the seeds; the seed std uses ``ddof=1`` (0 with one seed).
    """
    out = {}
    for c in configs:
        st = [j.abs_e for j in c.jobs if j.abs_e is not None]
        if not st:
            continue
        per_seed = np.array([s1 / n for n, s1, _ in st])
        n = sum(s[0] for s in st)
        m = sum(s[1] for s in st) / n
        sd_all = math.sqrt(max(0.0, sum(s[2] for s in st) / n - m * m))
        sd_seed = float(per_seed.std(ddof=1)) if per_seed.size > 1 else 0.0
        out[c.label] = (float(per_seed.mean()), sd_all, sd_seed)
    return out


# --------------------------------------------------------------------------- report


def best_rl(configs: Sequence[Configuration], table: Table, controller: str) -> str | None:
    """The trained configuration of ``controller`` with the lowest mean ``all`` MSE."""
    cands = [
        c.label
        for c in configs
        if c.trained and c.controller == controller and math.isfinite(table[c.label]["mse"])
    ]
    return min(cands, key=lambda lab: (table[lab]["mse"], lab)) if cands else None


def _num(x: float) -> str:
    return sig3(x)


def write_kpis_csv(path: Path, configs: Sequence[Configuration], stats: Mapping) -> Path:
    """The long-format ``kpis.csv`` (see the module docstring)."""
    by_label = {c.label: c for c in configs}
    with atomic.open_atomic(path, "w", newline="") as f:
        w = csv.writer(f)
        head = ["scenario", "config", "controller", "algo", "reward", "n_seeds", "seeds"]
        w.writerow(head + [f"{k}_{s}" for k in KPI_COLUMNS for s in ("mean", "lo", "hi", "rank")])
        for sc, rows in stats.items():
            ranks = rank(mean_table(rows))
            for label, row in rows.items():
                c = by_label[label]
                cells = [sc, label, c.controller, c.algo, c.reward, len(c.jobs)]
                cells.append(";".join(str(s) for s in c.seeds))
                for k in KPI_COLUMNS:
                    cells += [repr(v) if math.isfinite(v) else "nan" for v in row[k]]
                    cells.append(ranks[label].get(k, ""))
                w.writerow(cells)
    return path


def _md_table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return lines + ["| " + " | ".join(r) + " |" for r in rows]


def heldout_md(stats: Mapping) -> list[str]:
    """In-distribution (``all``) and held-out (``all_heldout``) KPIs side by side."""
    if HELDOUT_ROW not in stats or "all" not in stats:
        return []
    keys = ("mse", "rei", "t_rec_s", "recovered")
    lines = ["## In-distribution vs held-out attacks (mean over seeds)", ""]
    lines.append(
        "`all`: mean over the evaluation scenarios (the training attacks at their nominal "
        "magnitudes, random timing); `all_heldout`: mean over the held-out scenarios, never in "
        "`train.attacks`."
    )
    lines.append("")
    t_in, t_out = mean_table(stats["all"]), mean_table(stats[HELDOUT_ROW])
    header = ["configuration"]
    header += [f"{kpi_label(k)} {row}" for k in keys for row in ("all", HELDOUT_ROW)]
    rows = [
        [f"`{lab}`", *(_num(t[lab][k]) for k in keys for t in (t_in, t_out))]
        for lab in t_in
        if lab in t_out
    ]
    return [*lines, *_md_table(header, rows), ""]


def write_kpis_md(
    path: Path,
    res: ReportResult,
    sweep_dir: Path,
    configs: Sequence[Configuration],
    stats: Mapping,
    errs: Mapping,
    sections: Sequence[str] = (),
) -> Path:
    """The readable ``kpis.md``; ``sections`` (markdown lines) go before the skipped jobs.

    Each section writer returns its lines: a heading, a blank line, the body, a blank line.
    """
    lines = _md_summary(res, sweep_dir)
    if not res.configurations:
        lines += ["No finished job found.", ""]
    else:
        tab = mean_table(stats["all"])
        lines += _md_best(res, tab)
        lines += _md_kpis_all(res, stats["all"], configs)
        lines += _md_ranks(tab)
        lines += _md_per_scenario(stats)
        if errs:
            lines += _md_abs_error(errs)
    lines += list(sections)
    lines += _md_skipped_notes_files(res)
    atomic.write_text(path, "\n".join(lines))
    return path


def _n_trained(res: ReportResult) -> int:
    return sum("/none" not in lab for lab in res.configurations)


def _md_summary(res: ReportResult, sweep_dir: Path) -> list[str]:
    n_tr, n = _n_trained(res), len(res.configurations)
    return [
        f"# Sweep report: `{sweep_dir}`",
        "",
        f"Jobs read: {res.n_jobs}; skipped: {len(res.skipped)}; configurations: "
        f"{n} ({n_tr} trained, {n - n_tr} baselines).",
        "",
    ]


def _md_best(res: ReportResult, tab: Table) -> list[str]:
    """The best configurations by resilience and by error, and the best RL-MPC and RL-PID."""
    pool = "among the trained configurations" if _n_trained(res) else "no trained run: among all"

    def vals(label: str, keys: Sequence[str]) -> str:
        return ", ".join(f"{LABELS[k]} {_num(tab[label][k])}" for k in keys)

    lines = ["## Best configurations", ""]
    for name, best, keys in (
        ("resilience", res.best_resilience, RESILIENCE_KPIS),
        ("error", res.best_error, ERROR_KPIS),
    ):
        crit = " and ".join(kpi_label(k) for k in keys)
        txt = f"`{best}` ({vals(best, keys)})" if best else "n/a (no data)"
        lines.append(f"* **Best by {name}** (best mean rank over {crit}, {pool}): {txt}")
        overall = best_by(tab, keys)
        if overall and overall != best:
            lines.append(f"  * including baselines: `{overall}` ({vals(overall, keys)})")
    rl = [f"{n} `{b}`" for n, b in (("RL-MPC", res.best_rl_mpc), ("RL-PID", res.best_rl_pid)) if b]
    if rl:
        lines.append(f"* Best by mean MSE: {', '.join(rl)} (drawn in dynamic_response.png).")
    return [*lines, ""]


def _md_keys() -> list[str]:
    """The KPI columns of the ``all`` and ranks tables (the literal ``adc`` only in kpis.csv)."""
    return [k for k in KPI_COLUMNS if k != "adc"]


def _md_kpis_all(
    res: ReportResult, all_stats: Mapping, configs: Sequence[Configuration]
) -> list[str]:
    """Scenario ``all``: mean over seeds ± the CI half-width of every KPI."""
    seeds = {c.label: c.seeds for c in configs}
    keys = _md_keys()
    rows = []
    for label, row in all_stats.items():
        cells = [f"`{label}`", ", ".join(str(s) for s in seeds[label])]
        for k in keys:
            m, lo, hi = row[k]
            cells.append(_num(m) if not math.isfinite(lo) else f"{_num(m)} ± {_num((hi - lo) / 2)}")
        rows.append(cells)
    return [
        "## KPIs, scenario `all`",
        "",
        f"Mean over seeds ± half-width of the {CI_LEVEL:.0%} percentile-bootstrap CI of the "
        f"mean ({res.n_boot} resamples; exact bounds in kpis.csv; one seed: ± 0).",
        "",
        *_md_table(["configuration", "seeds", *(kpi_label(k) for k in keys)], rows),
        "",
        "AdC is `adc_ratio` (docs/model.md, KPIs); the literal `adc` is in kpis.csv.",
        "",
    ]


def _md_ranks(tab: Table) -> list[str]:
    """Scenario ``all``: each KPI's rank and the mean ranks behind the best picks."""
    ranks = rank(tab)
    rkeys = [k for k in _md_keys() if k in KPI_DIRECTION]
    rows = []
    for label in tab:
        rr = ranks[label]
        res_r = np.mean([rr[k] for k in RESILIENCE_KPIS])
        err_r = np.mean([rr[k] for k in ERROR_KPIS])
        rows.append([f"`{label}`", *(str(rr[k]) for k in rkeys), f"{res_r:g}", f"{err_r:g}"])
    header = ["configuration", *(kpi_label(k) for k in rkeys)]
    header += ["mean rank ReI, MaM", "mean rank MSE, IAE"]
    return ["## Ranks, scenario `all` (1 = best)", "", *_md_table(header, rows), ""]


def _md_per_scenario(stats: Mapping) -> list[str]:
    """A table of means per evaluation scenario."""
    skeys = ("mse", "iae", "adc_ratio", "mam", "rei", "t_rec_s", "recovered")
    lines = ["## Per scenario (mean over seeds)", ""]
    for sc in (s for s in stats if s != "all"):
        t = mean_table(stats[sc])
        rows = [[f"`{lab}`", *(_num(t[lab][k]) for k in skeys)] for lab in t]
        lines += [f"### {sc}", ""]
        lines += _md_table(["configuration", *(kpi_label(k) for k in skeys)], rows)
        lines.append("")
    return lines


def _md_abs_error(errs: Mapping) -> list[str]:
    """Mean and spread of the absolute tracking error."""
    rows = [[f"`{lab}`", *(_num(x) for x in v)] for lab, v in errs.items()]
    return [
        "## Mean |e|",
        "",
        "e = r − y (true output) over all scenarios, episodes and steps; std over all "
        "samples (seeds pooled) and across seeds of the per-seed mean |e|.",
        "",
        *_md_table(["configuration", "mean |e|", "std (samples)", "std (seeds)"], rows),
        "",
    ]


def _md_skipped_notes_files(res: ReportResult) -> list[str]:
    lines = []
    if res.rebuilt:
        lines += ["## Jobs rebuilt from MLflow", ""]
        lines += [f"* `{d}`: {why}" for d, why in res.rebuilt]
        lines.append("")
    if res.skipped:
        lines += ["## Skipped jobs", ""]
        lines += [f"* `{d}`: {why}" for d, why in res.skipped]
        lines.append("")
    if res.notes:
        lines += ["## Notes", ""] + [f"* {n}" for n in res.notes] + [""]
    return lines + ["## Files", ""] + [f"* {p.name}" for p in res.files] + ["* kpis.md", ""]


# --------------------------------------------------------------------------- entry points


def _draw_figures(out: Path, configs, tab: Table, paired, res: ReportResult) -> None:
    """The report's figures; one that fails is logged and noted, the others still drawn."""
    for name, draw in (
        ("forest", lambda: rp.forest_figure(out, configs, paired, res)),
        ("radar", lambda: rp.radars(out, configs, tab, res)),
        ("dynamic_response", lambda: rp.dynamic_figure(out, configs, res)),
        ("training_curves", lambda: rp.training_figures(out, configs, res)),
    ):
        try:
            draw()
        except Exception as exc:  # one broken figure must not cost the tables
            log.exception("report figure %s failed", name)
            res.notes.append(f"figure {name} failed: {type(exc).__name__}: {exc}")


def build_report(
    sweep_dir: Path,
    out_dir: Path | None = None,
    *,
    tracking_uri: str | None = None,
    parent_run_id: str | None = None,
    n_boot: int = N_BOOT,
    seed: int = BOOT_SEED,
) -> ReportResult:
    """Read every job below ``sweep_dir`` and write the report into ``out_dir``.

    Args:
        sweep_dir: the sweep (multirun) directory.
        out_dir: output folder (default ``<sweep_dir>/report``).
        tracking_uri: with ``parent_run_id``, log the report files as artifacts (under
            ``report/``) of that MLflow run, the best configurations as tags.
        parent_run_id: see ``tracking_uri``.
        n_boot: bootstrap resamples.
        seed: RNG seed of the bootstrap.
    """
    sweep_dir = Path(sweep_dir)
    if not sweep_dir.is_dir():
        raise FileNotFoundError(f"sweep directory not found: {sweep_dir}")
    if (tracking_uri is None) != (parent_run_id is None):
        raise ValueError("tracking_uri and parent_run_id must be given together")
    out = Path(out_dir) if out_dir is not None else sweep_dir / "report"
    out.mkdir(parents=True, exist_ok=True)
    for pattern in OUTPUT_PATTERNS:  # a re-run must not leave figures of a former state behind
        for old in out.glob(pattern):
            old.unlink()
    jobs, skipped, rebuilt = [], [], []
    for d in find_job_dirs(sweep_dir, exclude=out):
        rel = str(d.relative_to(sweep_dir)) or "."
        try:
            jobs.append(load_job(d))
        except ValueError as exc:
            job, rid_or_why = report_rebuild.rebuild(d, str(exc), load_job)
            if job is None:
                skipped.append((rel, rid_or_why))
                continue
            jobs.append(job)
            rebuilt.append((rel, f"{exc}: rebuilt from its FINISHED MLflow run {rid_or_why}"))
    configs = group_jobs(jobs)
    stats = summarise(configs, n_boot, seed) if configs else {}
    tab = mean_table(stats["all"]) if configs else {}
    trained = [c.label for c in configs if c.trained]
    res = ReportResult(
        out_dir=out,
        files=[],
        n_jobs=len(jobs),
        skipped=skipped,
        rebuilt=rebuilt,
        configurations=[c.label for c in configs],
        best_resilience=best_by(tab, RESILIENCE_KPIS, trained or None) if tab else None,
        best_error=best_by(tab, ERROR_KPIS, trained or None) if tab else None,
        best_rl_mpc=best_rl(configs, tab, "mpc"),
        best_rl_pid=best_rl(configs, tab, "pid"),
        n_boot=n_boot,
    )
    res.files.append(write_kpis_csv(out / "kpis.csv", configs, stats))
    errs = abs_error_stats(configs)
    metrics = report_paired.scenario_metrics(scenarios_of(configs) if configs else [])
    paired = report_paired.paired_table(configs, metrics, n_boot=n_boot, seed=seed)
    if configs:
        _draw_figures(out, configs, tab, paired, res)
        if not trained:
            res.notes.append(
                "only baselines in the sweep: no forest, radar or training-curve figures"
            )
    claims = report_claims.evaluate_claims(configs, n_boot, seed)
    canary = report_canary.canary_rows(configs, n_boot, seed)
    res.leaking = report_canary.leaking(canary)
    res.files.append(report_paired.write_paired_csv(out / "paired.csv", paired))
    head = report_canary.verdict_line(canary)
    others = report_claims.other_rewards(configs)
    res.files.append(report_claims.write_claims_md(out / "claims.md", claims, n_boot, head, others))
    res.claims = {c.number: c.verdict for c in claims}
    canary_files, canary_md = report_canary.write(out, configs, n_boot, seed)
    res.files += canary_files
    sections = heldout_md(stats) + canary_md + report_paired.paired_md(paired, n_boot)
    sections += rp.forest_md(res)
    sections += report_claims.claims_md(claims, n_boot, others)
    det_files, det_md = report_detection.write(out, configs, n_boot, seed)
    res.files += det_files
    sections += det_md
    gap_files, gap_md = report_oracle.write(
        out, configs, scenarios_of(configs) if configs else [], n_boot, seed
    )
    res.files += gap_files
    sections += gap_md
    rob_files, rob_md = report_robustness.write(out, configs, n_boot, seed)
    res.files += rob_files
    sections += rob_md
    res.files.append(write_kpis_md(out / "kpis.md", res, sweep_dir, configs, stats, errs, sections))
    if tracking_uri is not None and parent_run_id is not None:
        _log_report(tracking_uri, parent_run_id, res)
    return res


def _log_report(uri: str, run_id: str, res: ReportResult) -> None:
    from cps_bench.records import tracking

    tags = {
        "report.best_resilience": res.best_resilience,
        "report.best_error": res.best_error,
        "report.best_rl_mpc": res.best_rl_mpc,
        "report.best_rl_pid": res.best_rl_pid,
    }
    tracking.log_to_run(
        uri,
        run_id,
        metrics={
            "report/n_jobs": res.n_jobs,
            "report/n_skipped": len(res.skipped),
            "report/n_configurations": len(res.configurations),
        },
        tags={k: v for k, v in tags.items() if v is not None},
        artifacts_dir=res.out_dir,
        artifact_path="report",
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: ``python -m cps_bench.report <sweep dir> [options]``."""
    ap = argparse.ArgumentParser(
        prog="python -m cps_bench.report", description="Figures and KPI tables of a sweep."
    )
    ap.add_argument("sweep_dir", type=Path, help="sweep (multirun) directory")
    ap.add_argument("--out", type=Path, default=None, help="output dir (default <sweep>/report)")
    ap.add_argument("--tracking-uri", default=None, help="MLflow tracking URI")
    ap.add_argument("--parent-run-id", default=None, help="MLflow run to attach the report to")
    ap.add_argument("--n-boot", type=int, default=N_BOOT, help="bootstrap resamples")
    ap.add_argument(
        "--allow-missing",
        action="store_true",
        help="exit 0 although jobs are missing (crashed, or files unreadable and no FINISHED run)",
    )
    args = ap.parse_args(argv)
    if not args.sweep_dir.is_dir():
        ap.error(f"sweep directory not found: {args.sweep_dir}")
    if (args.tracking_uri is None) != (args.parent_run_id is None):
        ap.error("--tracking-uri and --parent-run-id go together")
    if args.n_boot < 1:
        ap.error("--n-boot must be >= 1")
    res = build_report(
        args.sweep_dir,
        args.out,
        tracking_uri=args.tracking_uri,
        parent_run_id=args.parent_run_id,
        n_boot=args.n_boot,
    )
    print(res.summary())
    if res.missing and not args.allow_missing:
        print(f"error: {res.missing_line()}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
