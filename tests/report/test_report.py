"""Sweep report on a synthetic sweep directory with known KPIs."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from cps_bench.report import build as report
from cps_bench.report import plots as rp
from tests.stores import fresh_store

CONTROLLERS, ALGOS, REWARDS, SEEDS = (
    ("pid", "mpc"),
    ("ppo", "ddpg"),
    ("exp", "pro", "lya", "lin"),
    (0, 1),
)
SCEN = ("none", "drift", "noise", "dos", "fdi")
N = 30  # episode length of the synthetic trajectories
BEST_ERROR, BEST_RES = "pid/ddpg/pro", "mpc/ppo/lya"


def _base(controller: str, algo: str, reward: str) -> dict[str, float]:
    """Mean KPIs (over the two seeds) of a configuration."""
    label = report.config_label(controller, algo, reward)
    if algo == "none":
        i = {"pid": 0, "mpc": 1, "adaptive": 2}[controller]
        mse = 5.0 + i
        rei = mam = 0.99 if controller == "mpc" else 0.3  # a baseline beats every RL run here
        train, cpu = 0.0, math.nan
    else:
        i = CONTROLLERS.index(controller) * 8 + ALGOS.index(algo) * 4 + REWARDS.index(reward)
        mse = 0.2 if label == BEST_ERROR else 1.0 + 0.1 * i
        rei = mam = 0.95 if label == BEST_RES else 0.5 + 0.01 * i
        train, cpu = 100.0 + i, 50.0
    return {
        "mse": mse,
        "iae": 10.0 * mse,
        "du": 0.01,
        "adc": 0.5,
        "adc_ratio": rei,
        "mam": mam,
        "mam_mean": mam,
        "rei": rei,
        "rei_rel": rei,
        "t_rec_s": 3.0 * mse,
        "recovered": 1.0,
        "step_time_max_ms": 1.0,  # constant across the sweep: its radar axis maps to 1
        "step_time_mean_ms": 0.5,
        "step_time_p99_ms": 0.9,
        "train_time_s": train,
        "train_cpu_s": train,
        "cpu_pct": cpu,
        "mpc_fallbacks": 0.0,
    }


def _abs_e(label: str, seed: int) -> float:
    """Constant |e| of a job's trajectories."""
    return (0.05 + 0.01 * (sum(map(ord, label)) % 7)) * (1.0 + 0.5 * seed)


def _write_job(
    d: Path, controller: str, algo: str, reward: str, seed: int, *, traj=True, curves=True
) -> None:
    (d / ".hydra").mkdir(parents=True)
    (d / ".hydra" / "config.yaml").write_text(
        f"seed: {seed}\ncontroller:\n  name: {controller}\n  ny: 20\n"
        f"algo:\n  name: {algo}\nreward:\n  name: {reward}\n  kappa: 10.0\n"
    )
    (d / "eval").mkdir()
    base = _base(controller, algo, reward)
    factor = 0.9 if seed == 0 else 1.1  # seed values around the configuration mean
    with (d / "eval" / "kpis.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scenario", *report.KPI_COLUMNS])
        for i, sc in enumerate((*SCEN, "all")):
            s = 1.0 if sc == "all" else 0.8 + 0.1 * i
            w.writerow([sc, *(repr(base[k] * factor * s) for k in report.KPI_COLUMNS)])
    if traj:
        e = _abs_e(report.config_label(controller, algo, reward), seed)
        with (d / "eval" / "trajectories.csv").open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(
                [
                    "scenario",
                    "episode",
                    "k",
                    "t",
                    "r",
                    "y",
                    "y_meas",
                    "u",
                    "tau",
                    "attack",
                    "kp",
                    "ki",
                    "kd",
                    "w_y",
                    "w_du",
                ]
            )
            for sc in SCEN:
                for k in range(N):
                    r = 1.0 if k < 5 else 2.0
                    att = int(sc != "none" and 15 <= k < 21)
                    w.writerow(
                        [sc, 0, k, k * 0.1, r, r - e, r - e, 1.0, 2.0, att, 1, 0.5, 0, "", ""]
                    )
    if curves and algo != "none":
        (d / "train").mkdir()
        step = 100 if seed == 0 else 250
        with (d / "train" / "curves.csv").open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["frames", "name", "value"])
            for fr in range(0, 1001, step):
                w.writerow([fr, "train/episode_return", -100 + fr / 10 + seed])
                w.writerow([fr, "train/loss_objective", 1.0 / (1 + fr)])


@pytest.fixture(scope="module")
def sweep(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("sweep")
    n = 0
    for c in CONTROLLERS:
        for a in ALGOS:
            for r in REWARDS:
                for s in SEEDS:
                    # nested below a sub-folder: jobs are found at any depth
                    _write_job(root / "grid" / f"{n}_{c}_{a}_{r}_s{s}", c, a, r, s)
                    n += 1
    for c in ("pid", "mpc"):
        for s in SEEDS:
            # the reward of a baseline is ignored; seed 1 without trajectories (optional file)
            _write_job(root / f"{n}_{c}_none_s{s}", c, "none", REWARDS[s], s, traj=s == 0)
            n += 1
    crashed = root / f"{n}_mpc_ddpg_lya_s9"
    (crashed / ".hydra").mkdir(parents=True)
    (crashed / ".hydra" / "config.yaml").write_text("seed: 9\ncontroller: {name: mpc}\n")
    return root


@pytest.fixture(scope="module")
def built(sweep) -> report.ReportResult:
    return report.build_report(sweep, n_boot=500)


def _configs(sweep: Path) -> list[report.Configuration]:
    dirs = [d for d in report.find_job_dirs(sweep) if (d / "eval" / "kpis.csv").is_file()]
    return report.group_jobs(report.load_job(d) for d in dirs)


def _table(sweep: Path) -> report.Table:
    configs = _configs(sweep)
    return report.mean_table(report.summarise(configs, n_boot=10)["all"])


# --------------------------------------------------------------------------- statistics


def test_kpi_columns():
    spec = "mse, iae, du, adc, adc_ratio, mam, mam_mean, rei, rei_rel, t_rec_s, recovered, "
    spec += "step_time_max_ms, step_time_mean_ms, step_time_p99_ms, train_time_s, train_cpu_s, "
    spec += "cpu_pct, mpc_fallbacks"
    assert tuple(spec.split(", ")) == report.KPI_COLUMNS


def test_normalise_orientation_constant_and_nan():
    tab = {
        "a": {"mse": 1.0, "rei": 0.2, "cpu_pct": 7.0, "du": math.nan, "iae": math.nan},
        "b": {"mse": 3.0, "rei": 0.8, "cpu_pct": 7.0, "du": 2.0, "iae": math.nan},
        "c": {"mse": 2.0, "rei": 0.5, "cpu_pct": 7.0, "du": 4.0, "iae": math.nan},
    }
    n = report.normalise(tab, ("mse", "rei", "cpu_pct", "du", "iae", "mam"))
    assert [n[k]["mse"] for k in "abc"] == [1.0, 0.0, 0.5]  # lower is better: best -> 1
    assert [n[k]["rei"] for k in "abc"] == pytest.approx([0.0, 1.0, 0.5])  # higher is better
    assert [n[k]["cpu_pct"] for k in "abc"] == [1.0, 1.0, 1.0]  # constant axis
    assert math.isnan(n["a"]["du"]) and n["b"]["du"] == 1.0 and n["c"]["du"] == 0.0
    assert all(math.isnan(n[k]["iae"]) and math.isnan(n[k]["mam"]) for k in "abc")
    assert set(report.normalise(tab)["a"]) == set(report.RADAR_KPIS)


def test_rank_direction_ties_nan():
    tab = {
        "a": {"mse": 1.0, "rei": 0.9},
        "b": {"mse": 3.0, "rei": 0.9},
        "c": {"mse": 1.0, "rei": math.nan},
        "d": {"mse": 2.0, "rei": 0.1},
    }
    r = report.rank(tab, ("mse", "rei"))
    assert {k: v["mse"] for k, v in r.items()} == {"a": 1, "b": 4, "c": 1, "d": 3}
    assert {k: v["rei"] for k, v in r.items()} == {"a": 1, "b": 1, "c": 4, "d": 3}
    assert "mpc_fallbacks" not in report.rank(tab)["a"]  # no direction: not ranked
    assert report.best_by(tab, ("mse", "rei")) == "a"
    assert report.best_by(tab, ("mse", "rei"), ["b", "c", "d"]) == "c"  # (1+4)/2 < (3+3)/2
    assert report.best_by({"x": {"mse": math.nan}}, ("mse",)) is None


def test_bootstrap_ci():
    # two seeds a, b: the resampled means are a, (a+b)/2, b with p = 1/4, 1/2, 1/4
    assert report.bootstrap_ci([1.0, 3.0]) == (2.0, 1.0, 3.0)
    m, lo, hi = report.bootstrap_ci([0.1, 0.4, 0.2, 0.9])
    assert 0.1 <= lo < m < hi <= 0.9
    assert report.bootstrap_ci([0.1, 0.4, 0.2, 0.9]) == (m, lo, hi)  # reproducible
    assert report.bootstrap_ci([2.5, 2.5]) == (2.5, 2.5, 2.5)
    assert report.bootstrap_ci([7.0]) == (7.0, 7.0, 7.0)
    assert report.bootstrap_ci([math.nan, 4.0]) == (4.0, 4.0, 4.0)
    assert all(math.isnan(x) for x in report.bootstrap_ci([math.nan]))


def test_curve_band_common_grid():
    a = (np.array([0.0, 100.0, 200.0]), np.array([0.0, 1.0, 2.0]))
    b = (np.array([0.0, 250.0]), np.array([1.0, 3.5]))
    f, m, lo, hi = report.curve_band([a, b])
    assert list(f) == [0.0, 100.0, 200.0]  # union inside the common range [0, 200]
    assert m == pytest.approx([0.5, 1.5, 2.5])
    assert list(lo) == [0.0, 1.0, 2.0] and list(hi) == pytest.approx([1.0, 2.0, 3.0])
    assert report.curve_band([]) is None


def test_attack_spans():
    t = np.arange(10) * 0.1
    att = np.array([0, 0, 1, 1, 0, 0, 0, 1, 1, 1])
    spans = rp._attack_spans(t, att)
    assert np.allclose(spans, [(0.2, 0.4), (0.7, 1.0)])
    assert rp._attack_spans(t, np.zeros(10)) == []


# --------------------------------------------------------------------------- whole sweep


def test_files_and_summary(built, sweep):
    out = sweep / "report"
    assert built.out_dir == out
    names = {p.name for p in built.files}
    expected = {"kpis.csv", "kpis.md", "dynamic_response.png", "forest.png"}
    expected |= {"paired.csv", "claims.md"}
    for c in CONTROLLERS:
        for a in ALGOS:
            expected |= {f"radar_{c}_{a}.png", f"training_curves_{c}_{a}.png"}
    assert names == expected
    assert all((out / n).stat().st_size > 0 for n in expected)
    assert built.n_jobs == 36
    assert len(built.configurations) == 18 and built.configurations[-2:] == ["pid/none", "mpc/none"]
    assert built.notes == []
    s = built.summary()
    assert "jobs read: 36, skipped: 1, configurations: 18" in s and BEST_RES in s


def test_crashed_job_skipped_and_listed(built, sweep):
    assert len(built.skipped) == 1
    d, why = built.skipped[0]
    assert d == "36_mpc_ddpg_lya_s9" and "kpis.csv" in why
    md = (sweep / "report" / "kpis.md").read_text()
    assert "## Skipped jobs" in md and "36_mpc_ddpg_lya_s9" in md


def test_radar_one_polygon_per_reward(built):
    assert set(built.radars) == {f"{c}_{a}" for c in CONTROLLERS for a in ALGOS}
    info = built.radars["pid_ddpg"]
    assert info.n_polygons == 4 and list(info.series) == list(REWARDS)
    assert info.reference == "pid/none"  # normalised against the fixed start, drawn at 0 %
    assert info.axis_labels[0] == "MSE ↓" and "ReI ↑" in info.axis_labels
    mse, rei = info.axis_labels.index("MSE ↓"), info.axis_labels.index("ReI ↑")
    assert info.series["pro"][mse] == pytest.approx(100 * (5.0 - 0.2) / 5.0)  # lower: positive
    assert info.series["exp"][rei] == pytest.approx(100 * (0.5 + 0.01 * 4 - 0.3) / 0.3)
    assert info.limit == 50.0  # the largest extent: these changes go beyond it


def test_normalisation_across_the_sweep(sweep):
    n = report.normalise(_table(sweep))
    assert n[BEST_ERROR]["mse"] == 1.0 and n["mpc/none"]["mse"] == 0.0  # worst MSE: a baseline
    assert n["mpc/none"]["rei"] == 1.0 and 0.0 < n[BEST_RES]["rei"] < 1.0  # baselines included
    assert n["pid/none"]["rei"] == 0.0
    assert all(v["step_time_max_ms"] == 1.0 for v in n.values())  # constant axis
    assert math.isnan(n["pid/none"]["cpu_pct"]) and n[BEST_RES]["cpu_pct"] == 1.0


def test_best_picks(built, sweep):
    assert built.best_error == BEST_ERROR
    assert built.best_resilience == BEST_RES  # among trained runs (mpc/none has higher ReI)
    assert built.best_rl_pid == BEST_ERROR
    assert built.best_rl_mpc == "mpc/ppo/exp"  # lowest MSE among the trained MPC runs
    md = (sweep / "report" / "kpis.md").read_text()
    assert "**Best by resilience** (best mean rank over ReI ↑ and MaM ↑" in md
    assert f"`{BEST_RES}`" in md and f"`{BEST_ERROR}`" in md
    assert "including baselines: `mpc/none`" in md


def test_kpis_csv_layout(built, sweep):
    with (sweep / "report" / "kpis.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 6 * 18
    assert [r["scenario"] for r in rows[::18]] == ["all", *SCEN]
    best = next(r for r in rows if r["scenario"] == "all" and r["config"] == BEST_ERROR)
    assert (best["controller"], best["algo"], best["reward"]) == ("pid", "ddpg", "pro")
    assert best["n_seeds"] == "2" and best["seeds"] == "0;1"
    assert float(best["mse_mean"]) == pytest.approx(0.2)
    assert float(best["mse_lo"]) == pytest.approx(0.18) and float(best["mse_hi"]) == pytest.approx(
        0.22
    )
    assert best["mse_rank"] == "1" and best["iae_rank"] == "1" and best["mpc_fallbacks_rank"] == ""
    base = next(r for r in rows if r["scenario"] == "drift" and r["config"] == "pid/none")
    assert base["reward"] == "" and base["cpu_pct_mean"] == "nan" and base["mse_rank"] == "17"
    assert float(base["mse_mean"]) == pytest.approx(5.0 * 0.9)  # the drift row of the jobs


def test_error_stats(sweep):
    errs = report.abs_error_stats(_configs(sweep))
    a = _abs_e(BEST_RES, 0)
    mean, sd_all, sd_seed = errs[BEST_RES]
    assert mean == pytest.approx(1.25 * a)
    assert sd_all == pytest.approx(0.25 * a)
    assert sd_seed == pytest.approx(0.5 * a / math.sqrt(2))
    assert errs["mpc/none"] == pytest.approx((_abs_e("mpc/none", 0), 0.0, 0.0))  # one seed


def test_dynamic_response_traces(tmp_path):
    t = np.arange(N) * 0.1
    r, att = np.full(N, 2.0), (t >= 1.5).astype(float)
    tr = [rp.Trace("mpc/ppo/lya", "rl", {"dos": (t, r)}), rp.Trace("pid/none", "pid", {})]
    info = rp.dynamic_response(tmp_path / "d.png", "x", {"dos": (t, r, att)}, tr)
    assert info.drawn == {"dos": ["mpc/ppo/lya"]} and (tmp_path / "d.png").is_file()
    assert info.diffs == {}  # no trace names a start: no difference panels


# --------------------------------------------------------------------------- edge cases


def _baselines_only(root: Path) -> Path:
    for c in ("pid", "mpc"):
        _write_job(root / f"{c}_none", c, "none", "lya", 0, traj=c == "pid")
    return root


def test_only_baselines_single_seed(tmp_path):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "radar_pid_ppo.png").write_bytes(b"stale")  # from a former report
    (tmp_path / "out" / "mine.txt").write_text("kept")
    res = report.build_report(_baselines_only(tmp_path / "sweep"), tmp_path / "out", n_boot=50)
    assert not (tmp_path / "out" / "radar_pid_ppo.png").exists()
    assert (tmp_path / "out" / "mine.txt").is_file()
    names = {p.name for p in res.files}
    assert names == {
        "kpis.csv",
        "kpis.md",
        "dynamic_response.png",
        "paired.csv",
        "claims.md",
    }
    assert res.radars == {} and res.best_rl_mpc is None and res.best_rl_pid is None
    assert res.best_error == "pid/none" and res.best_resilience == "mpc/none"
    assert any("only baselines" in n for n in res.notes)
    with (tmp_path / "out" / "kpis.csv").open(newline="") as f:
        row = next(csv.DictReader(f))
    assert row["mse_mean"] == row["mse_lo"] == row["mse_hi"] == repr(5.0 * 0.9)  # one seed


def test_empty_sweep(tmp_path):
    res = report.build_report(tmp_path)
    assert res.n_jobs == 0 and res.configurations == [] and res.best_error is None
    assert "No finished job" in (tmp_path / "report" / "kpis.md").read_text()
    assert (tmp_path / "report" / "kpis.csv").read_text().startswith("scenario,config,")


def test_cli(tmp_path, capsys):
    sweep = _baselines_only(tmp_path / "sweep")
    assert report.main([str(sweep), "--out", str(tmp_path / "o"), "--n-boot", "20"]) == 0
    out = capsys.readouterr().out
    assert "jobs read: 2, skipped: 0, configurations: 2" in out
    assert (tmp_path / "o" / "kpis.md").is_file()
    with pytest.raises(SystemExit):
        report.main([str(sweep), "--tracking-uri", "sqlite:///x.db"])  # needs --parent-run-id
    with pytest.raises(SystemExit):
        report.main([str(tmp_path / "missing")])
    with pytest.raises(ValueError, match="together"):
        report.build_report(sweep, parent_run_id="abc")


def test_logs_to_parent_run(tmp_path):
    from mlflow.tracking import MlflowClient

    from cps_bench.records import tracking

    uri = fresh_store(tmp_path)
    parent = tracking.start_parent(uri, "exp-report", "sweep")
    res = report.build_report(
        _baselines_only(tmp_path / "sweep"), tracking_uri=uri, parent_run_id=parent, n_boot=20
    )
    c = MlflowClient(uri)
    run = c.get_run(parent)
    assert run.data.tags["report.best_error"] == res.best_error == "pid/none"
    assert "report.best_rl_mpc" not in run.data.tags
    assert run.data.metrics["report/n_jobs"] == 2.0
    arts = {a.path for a in c.list_artifacts(parent, "report")}
    assert {"report/kpis.csv", "report/kpis.md", "report/dynamic_response.png"} <= arts


def test_tables_round_to_three_significant_digits():
    from cps_bench.report import build as report
    from cps_bench.report import claims as report_claims
    from cps_bench.report import detection as report_detection
    from cps_bench.report import paired as report_paired
    from cps_bench.report.stats import sig3

    assert [sig3(0.04051234), sig3(0.005061), sig3(12345.0), sig3(-0.5, sign=True)] == [
        "0.0405",
        "0.00506",
        "1.23e+04",
        "-0.5",
    ]
    assert sig3(float("nan")) == "nan" and sig3(0.25, sign=True) == "+0.25"
    # the writers of kpis.md, paired and claims tables and the detection section use it
    assert report._num(0.04051234) == "0.0405"
    assert report_paired._num(-0.0012345) == report_claims._num(-0.0012345) == "-0.00123"
    assert report_detection._n(0.0123456) == "0.0123"
