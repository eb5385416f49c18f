"""The paired "does learning help?" table and the paper's claims on a synthetic sweep whose
answers are known by construction."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from cps_bench.report import build as report
from cps_bench.report import claims as report_claims
from cps_bench.report import paired as report_paired

SEEDS = (0, 1, 2, 3, 4)
PATTERN = np.array([1.0, -1.0, 0.5, -0.5, 0.0])  # zero-mean seed effect
SCALE = {"ppo": 0.001, "ddpg": 0.01}  # DDPG spreads 10x more across seeds than PPO
LYA_NOISE = np.array([0.05, -0.05, 0.04, -0.04, 0.0])  # lya's ReI: +-, mean 0
BASE_MSE = {"pid": 0.5, "pid_simc": 0.3, "mpc": 0.2}
TRAINED_MSE = {"pid": 0.45, "mpc": 0.25}
TRAINED_REI = {"pid": 0.5, "mpc": 0.7}


def _kpis(controller: str, algo: str, reward: str, i: int) -> dict[str, dict[str, float]]:
    """KPIs of seed ``SEEDS[i]``.

    * MSE: `pro` 0.1 lower than every other reward (so `pro` dominates `exp`: claim 2 fails);
      RL-PID 0.45 vs fixed PID 0.5 (better), vs SIMC PID 0.3 (worse); RL-MPC 0.25 vs fixed
      MPC 0.2 (worse), `pro` 0.15 (better). Held-out MSE = 2 x MSE.
    * ReI: RL-MPC 0.2 above RL-PID on every seed (claim 4 holds); `lya` = the others + a
      zero-mean seed noise (claim 1 undecided); the baselines' ReI = the trained base.
    * train time: RL-PID 10 s slower than RL-MPC (claim 5 does not hold).
    """
    if algo == "none":
        mse, rei, train = BASE_MSE[controller], TRAINED_REI.get(controller, 0.5), 0.0
    else:
        eps = SCALE[algo] * PATTERN[i]
        mse = TRAINED_MSE[controller] - (0.1 if reward == "pro" else 0.0) + eps
        rei = TRAINED_REI[controller] + eps + (LYA_NOISE[i] if reward == "lya" else 0.0)
        train = (110.0 if controller == "pid" else 100.0) + PATTERN[i]
    row = {"mse": mse, "rei": rei, "train_cpu_s": train}
    return {"all": row, "all_heldout": {**row, "mse": 2 * mse}}


def _curve(controller: str, reward: str) -> tuple[np.ndarray, np.ndarray]:
    """Training return: `pro`, `lin` reach their final level at 1000 frames, `exp`, `lya` at
    5000; RL-PID at 500 and 4000 (so 90 % of the rise at 500 / 1000 and 3750 / 4500)."""
    frames = np.arange(0, 10001, 250, dtype=float)
    fast = controller == "pid"
    reach = (
        (500.0 if fast else 1000.0) if reward in ("pro", "lin") else (4000.0 if fast else 5000.0)
    )
    return frames, np.minimum(1.0, frames / reach)


def _jobs() -> list[report.Job]:
    jobs = []
    for c in ("pid", "mpc"):
        for a in ("ppo", "ddpg"):
            for r in ("exp", "pro", "lya", "lin"):
                for i, s in enumerate(SEEDS):
                    j = report.Job(Path(f"{c}_{a}_{r}_{s}"), c, a, r, s, _kpis(c, a, r, i))
                    j.curves = {report_claims.RETURN_CURVE: _curve(c, r)}
                    jobs.append(j)
    for c in ("pid", "pid_simc", "mpc"):
        for i, s in enumerate(SEEDS):
            jobs.append(
                report.Job(Path(f"{c}_none_{s}"), c, "none", "", s, _kpis(c, "none", "", i))
            )
    return jobs


@pytest.fixture(scope="module")
def configs() -> list[report.Configuration]:
    return report.group_jobs(_jobs())


# --------------------------------------------------------------------------- paired table


def test_paired_diff_and_verdicts():
    a = {0: 1.0, 1: 2.0, 2: 3.0, 9: 100.0}  # seed 9 has no partner: left out
    b = {0: 0.5, 1: 1.5, 2: 2.0}
    d = report_paired.paired_diff(a, b, n_boot=200)
    assert d.seeds == (0, 1, 2) and d.n == 3
    assert d.mean == pytest.approx((0.5 + 0.5 + 1.0) / 3)
    assert 0.5 <= d.lo <= d.mean <= d.hi <= 1.0
    assert d.config_mean == pytest.approx(2.0) and d.reference_mean == pytest.approx(4.0 / 3)
    assert report_paired.verdict(d, "min") == "worse"  # higher MSE
    assert report_paired.verdict(d, "max") == "better"  # higher ReI
    mixed = report_paired.paired_diff({0: 1.0, 1: -1.0, 2: 0.5}, {0: 0.0, 1: 0.0, 2: 0.0})
    assert mixed.lo < 0 < mixed.hi and report_paired.verdict(mixed, "min") == "undecided"
    one = report_paired.paired_diff({0: 5.0}, {0: 1.0})  # one seed: no CI, no verdict
    assert one.mean == 4.0 and report_paired.verdict(one, "min") == "undecided"
    none = report_paired.paired_diff({0: 5.0}, {1: 1.0})
    assert none.n == 0 and math.isnan(none.mean)


def test_paired_table_known_answers(configs):
    rows = report_paired.paired_table(configs, n_boot=500)
    # 16 trained configurations x 2 comparisons x 3 metrics
    assert len(rows) == 16 * 2 * 3
    got = {(r.config, r.reference, r.metric): r for r in rows}
    r = got[("pid/ppo/exp", "pid/none", "all.mse")]
    assert r.comparison == "fixed start" and r.diff.n == 5
    assert r.diff.mean == pytest.approx(-0.05) and r.verdict == "better"
    assert got[("pid/ppo/exp", "pid/none", "all_heldout.mse")].diff.mean == pytest.approx(-0.1)
    r = got[("pid/ppo/exp", "pid_simc/none", "all.mse")]
    assert r.comparison == "strongest baseline"
    assert r.diff.mean == pytest.approx(0.15) and r.verdict == "worse"
    assert got[("mpc/ddpg/lin", "mpc/none", "all.mse")].verdict == "worse"  # 0.25 vs 0.2
    assert got[("mpc/ddpg/pro", "mpc/none", "all.mse")].verdict == "better"  # 0.15 vs 0.2
    # the ReI differs from the baseline's by the zero-mean seed pattern only: undecided
    r = got[("pid/ddpg/exp", "pid/none", "all.rei")]
    assert r.diff.mean == pytest.approx(0.0, abs=1e-12) and r.verdict == "undecided"
    assert r.diff.lo < 0 < r.diff.hi


def test_paired_table_without_reference():
    jobs = [j for j in _jobs() if j.controller != "pid_simc" and j.label != "mpc/none"]
    rows = report_paired.paired_table(report.group_jobs(jobs), n_boot=50)
    refs = {(r.config.split("/")[0], r.reference) for r in rows}
    assert refs == {("pid", "pid/none")}  # mpc/none and pid_simc/none missing: rows left out


# --------------------------------------------------------------------------- claims


def test_claims_known_answers(configs):
    claims = {c.number: c for c in report_claims.evaluate_claims(configs, n_boot=500)}
    assert len(claims) == 6
    # (4) holds: RL-MPC's ReI is 0.2 above RL-PID's on every seed, in- and held-out
    assert claims[4].verdict == "holds"
    assert [t.mean for t in claims[4].tests] == pytest.approx([0.2, 0.2])
    # (5) holds: RL-PID converges 500 (pro, lin) and 750 (exp, lya) frames sooner; its 10 s
    # more training time is no part of it
    assert claims[5].verdict == "holds"
    assert claims[5].tests[0].mean == pytest.approx(-625.0) and claims[5].tests[0].hi < 0
    # (1) undecided: lya - r = zero-mean noise for every other reward
    assert claims[1].verdict == "undecided"
    assert len(claims[1].tests) == 3 * 2  # exp, pro, lin x (all, all_heldout)
    assert all(t.lo < 0 < t.hi and t.outcome == "undecided" for t in claims[1].tests)
    # (2) does not hold: pro has 0.1 lower MSE and the same ReI as exp (pro dominates exp)
    assert claims[2].verdict == "does not hold"
    outcomes = [p.outcome for p in claims[2].parts]  # vs pro, lya, lin
    assert outcomes == ["fails", "undecided", "undecided"]
    # (3) undecided: pro, lin converge 3500 (MPC) and 3250 (PID) frames sooner, but their ReI
    # is the same
    assert claims[3].verdict == "undecided"
    assert claims[3].tests[0].mean == pytest.approx(-3375.0)
    assert claims[3].tests[0].outcome == "holds"
    # (6) holds: PPO's spread is a tenth of DDPG's on MSE (and near it on ReI)
    assert claims[6].verdict == "holds"
    assert claims[6].tests[0].hi < 0 and claims[6].tests[0].mean < math.log(0.5)


def test_combine_rules():
    assert report_claims.combine(["holds", "undecided"], "any") == "holds"
    assert report_claims.combine(["fails", "undecided"], "any") == "fails"
    assert report_claims.combine(["undecided", "undecided"], "any") == "undecided"
    assert report_claims.combine(["holds", "holds"], "all") == "holds"
    assert report_claims.combine(["holds", "undecided"], "all") == "undecided"
    assert report_claims.combine(["holds", "fails"], "all") == "fails"
    assert report_claims.combine([], "all") == "undecided"


def test_converge_frames():
    f = np.arange(0, 1001, 100, dtype=float)
    assert report_claims.converge_frames(f, np.minimum(1.0, f / 500)) == 500.0  # 0.9 at 450
    assert report_claims.converge_frames(f, -np.minimum(1.0, f / 200)) == 200.0  # falling
    assert report_claims.converge_frames(f, np.ones_like(f)) == 0.0
    assert math.isnan(report_claims.converge_frames(np.array([]), np.array([])))


def test_claims_undecided_with_one_seed():
    jobs = [j for j in _jobs() if j.seed == 0]
    claims = report_claims.evaluate_claims(report.group_jobs(jobs), n_boot=50)
    assert [c.verdict for c in claims] == ["undecided"] * 6


# --------------------------------------------------------------------------- through the report


def _write(d: Path, job: report.Job) -> None:
    (d / ".hydra").mkdir(parents=True)
    tuning = "simc" if job.controller == "pid_simc" else "manual"
    ctrl = "pid" if job.controller == "pid_simc" else job.controller
    (d / ".hydra" / "config.yaml").write_text(
        f"seed: {job.seed}\ncontroller:\n  name: {ctrl}\n  tuning: {tuning}\n"
        f"algo:\n  name: {job.algo}\nreward:\n  name: {job.reward or 'lya'}\n"
    )
    (d / "eval").mkdir()
    with (d / "eval" / "kpis.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scenario", "mse", "rei", "train_cpu_s"])
        for sc, row in job.kpis.items():
            w.writerow([sc, row["mse"], row["rei"], row["train_cpu_s"]])
    if job.curves:
        (d / "train").mkdir()
        with (d / "train" / "curves.csv").open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["frames", "name", "value"])
            for fr, v in zip(*job.curves[report_claims.RETURN_CURVE], strict=True):
                w.writerow([int(fr), report_claims.RETURN_CURVE, v])


def test_report_writes_paired_csv_and_claims_md(tmp_path):
    for n, job in enumerate(_jobs()):
        _write(tmp_path / "sweep" / f"{n}_{job.path}", job)
    res = report.build_report(tmp_path / "sweep", n_boot=300)
    out = tmp_path / "sweep" / "report"
    assert "pid_simc/none" in res.configurations
    with (out / "paired.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == report_paired.PAIRED_COLUMNS and len(rows) == 96
    row = next(
        r
        for r in rows
        if (r["config"], r["reference"], r["metric"]) == ("pid/ppo/exp", "pid/none", "all.mse")
    )
    assert float(row["diff_mean"]) == pytest.approx(-0.05) and row["verdict"] == "better"
    assert row["seeds"] == "0;1;2;3;4" and float(row["rel_diff_pct"]) == pytest.approx(-10.0)
    claims = (out / "claims.md").read_text()
    assert "3 holds, 1 does not hold, 2 undecided." in claims
    assert "| 4 | RL-MPC is more resilient than RL-PID | **holds** |" in claims
    assert "| 5 | RL-PID trains faster than RL-MPC (sample efficiency) | **holds** |" in claims
    md = (out / "kpis.md").read_text()
    assert "## Does learning help? (paired over seeds)" in md
    assert "## The paper's claims, tested" in md
    assert "## In-distribution vs held-out attacks" in md
    # pid/none: MSE 0.5 in-distribution, 1.0 held out; ReI 0.5 in both
    assert "| `pid/none` | 0.5 | 1 | 0.5 | 0.5 |" in md
    assert res.claims == {
        1: "undecided",
        2: "does not hold",
        3: "undecided",
        4: "holds",
        5: "holds",
        6: "holds",
    }


def test_claim_5_rests_on_samples_not_on_the_clock():
    """RL-PID four times as long in CPU time but the same training curves: undecided (the
    frames to converge are equal); the same times and faster curves: holds."""

    def jobs(pid_time, pid_reach):
        out = []
        for c in ("pid", "mpc"):
            for a, r in ((a, r) for a in ("ppo", "ddpg") for r in ("exp", "lya")):
                for s in SEEDS:
                    row = {"mse": 0.1, "rei": 0.5, "train_cpu_s": pid_time if c == "pid" else 10.0}
                    j = report.Job(Path(f"{c}_{a}_{r}_{s}"), c, a, r, s,
                                   {"all": row, "all_heldout": row})  # fmt: skip
                    reach = pid_reach if c == "pid" else 4000.0
                    f = np.arange(0, 8001, 100, dtype=float)
                    j.curves = {report_claims.RETURN_CURVE: (f, np.minimum(1.0, f / reach))}
                    out.append(j)
        return report.group_jobs(out)

    slow_clock = report_claims.claim_pid_faster(jobs(40.0, 4000.0), n_boot=200)
    assert slow_clock.verdict == "undecided" and slow_clock.tests[0].mean == 0.0
    fast = report_claims.claim_pid_faster(jobs(10.0, 2000.0), n_boot=200)
    assert fast.verdict == "holds" and fast.tests[0].mean == pytest.approx(1800.0 - 3600.0)
