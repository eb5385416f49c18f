"""The clock canary of a sweep: does a schedule in time alone beat the best constant?

The canary (``controller=mpc controller.tuning=clock algo=none``, label ``mpc_clock/none``;
:mod:`cps_bench.controllers.search`) is the tuned MPC whose move suppression follows a
schedule in ``s_k = k/N`` alone, chosen on the training draws. It is compared, seed by seed
(same seed, same evaluation draws), with the best constant MPC (``mpc_tuned/none``): the
relative change of ``all.mse`` and ``all_heldout.mse`` per seed, its mean and 95 %
percentile-bootstrap CI. When the CI of either row lies below :data:`LEAK_THRESHOLD`
(−2 %), knowing *when* things happen pays on this task without any feedback, and a
resilience ranking on it rewards a clock: the study is flagged **leaking timing**.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

from cps_bench.records.csv_table import write_rows
from cps_bench.report.paired import by_seed
from cps_bench.report.stats import BOOT_SEED, CI_LEVEL, N_BOOT, bootstrap_ci, sig3

CANARY_LABEL = "mpc_clock/none"
CONSTANT_LABEL = "mpc_tuned/none"
LEAK_THRESHOLD = -0.02
"""A relative gain whose CI lies entirely below this flags the study as leaking timing."""
ROWS = ("all", "all_heldout")
CANARY_COLUMNS = (
    "scenario",
    "n_seeds",
    "seeds",
    "canary_mse",
    "constant_mse",
    "rel_gain_mean",
    "rel_gain_lo",
    "rel_gain_hi",
    "leaking",
)
"""Columns of ``canary.csv``, one row per scenario row (``all``, ``all_heldout``)."""


def canary_rows(configs: Sequence, n_boot: int = N_BOOT, seed: int = BOOT_SEED) -> list[dict]:
    """The canary's paired relative gain over the best constant; ``[]`` without both."""
    by_label = {c.label: c for c in configs}
    clock, const = by_label.get(CANARY_LABEL), by_label.get(CONSTANT_LABEL)
    if clock is None or const is None:
        return []
    rows = []
    for sc in ROWS:
        a, b = by_seed(clock, sc, "mse"), by_seed(const, sc, "mse")
        seeds = sorted(set(a) & set(b))
        if not seeds:
            continue
        rel = [a[s] / b[s] - 1.0 if b[s] > 0 else math.nan for s in seeds]
        mean, lo, hi = bootstrap_ci(rel, n_boot, seed=seed)
        rows.append(
            {
                "scenario": sc,
                "n_seeds": len(seeds),
                "seeds": ";".join(map(str, seeds)),
                "canary_mse": sum(a[s] for s in seeds) / len(seeds),
                "constant_mse": sum(b[s] for s in seeds) / len(seeds),
                "rel_gain_mean": mean,
                "rel_gain_lo": lo,
                "rel_gain_hi": hi,
                "leaking": bool(len(seeds) >= 2 and hi < LEAK_THRESHOLD),
            }
        )
    return rows


def leaking(rows: Sequence[dict]) -> bool | None:
    """``True`` when a row's CI lies below the threshold, ``None`` without the canary."""
    return None if not rows else any(r["leaking"] for r in rows)


def _pct(x: float) -> str:
    return f"{sig3(100.0 * x, sign=True)} %"


def canary_md(rows: Sequence[dict], n_boot: int = N_BOOT) -> list[str]:
    """The kpis.md section (and the verdict line claims.md repeats)."""
    lines = ["## Clock canary: does a schedule in time alone pay?", ""]
    if not rows:
        return lines + [f"No canary (`{CANARY_LABEL}` and `{CONSTANT_LABEL}`) in the sweep.", ""]
    lines += [verdict_line(rows), ""]
    lines.append(
        f"`{CANARY_LABEL}`: the MPC with `w_Δu` scheduled in `s_k = k/N` alone (window and "
        f"levels searched on the training draws), against the best constant MPC "
        f"`{CONSTANT_LABEL}`: relative change of the MSE per seed (same evaluation draws), "
        f"mean [{CI_LEVEL:.0%} percentile-bootstrap CI, {n_boot} resamples]. Leaking when "
        f"a CI lies below {_pct(LEAK_THRESHOLD)}. Every number in `canary.csv`."
    )
    lines += ["", "| row | seeds | canary MSE | constant MSE | change [CI] | leaking |",
              "|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        ci = f"{_pct(r['rel_gain_mean'])} [{_pct(r['rel_gain_lo'])}, {_pct(r['rel_gain_hi'])}]"
        lines.append(
            f"| `{r['scenario']}` | {r['n_seeds']} | {sig3(r['canary_mse'])} | "
            f"{sig3(r['constant_mse'])} | {ci} | {'**yes**' if r['leaking'] else 'no'} |"
        )
    return lines + [""]


def verdict_line(rows: Sequence[dict]) -> str:
    """One line: whether the study leaks timing, with the numbers behind it."""
    if not rows:
        return f"Clock canary: not in the sweep (`{CANARY_LABEL}`, `{CONSTANT_LABEL}`)."
    parts = ", ".join(
        f"{r['scenario']} {_pct(r['rel_gain_mean'])} "
        f"[{_pct(r['rel_gain_lo'])}, {_pct(r['rel_gain_hi'])}]"
        for r in rows
    )
    if leaking(rows):
        return (
            f"**This study leaks timing**: a schedule in time alone beats the best constant "
            f"MPC ({parts}); its resilience rankings reward knowing when attacks come."
        )
    return f"No timing leak: the clock canary gains nothing the CI can tell below −2 % ({parts})."


def write(out: Path, configs: Sequence, n_boot: int, seed: int) -> tuple[list[Path], list[str]]:
    """``canary.csv`` (when the sweep has the canary) and the kpis.md section."""
    rows = canary_rows(configs, n_boot, seed)
    files = [write_rows(out / "canary.csv", CANARY_COLUMNS, rows)] if rows else []
    return files, canary_md(rows, n_boot)
