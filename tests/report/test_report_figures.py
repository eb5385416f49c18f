"""The report's figures answer "does learning help?": the forest plot draws paired.csv's
numbers, the radars are normalised against the fixed start, the response figure tells every
line apart, the training curves are the return and the tracking error, titled in words."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from cps_bench.report import build as report
from cps_bench.report import plots as rp
from cps_bench.report.stats import relative_to

SEEDS = (0, 1, 2)
IN_DIST = ("none", "dos", "fdi")
HELD_OUT = ("fdi_strong", "drift_act")
BASE_MSE = {"pid": 0.5, "pid_simc": 0.4, "mpc": 0.2}
N = 40  # steps of the trajectories
TRAINED = ("pid/ppo/exp", "pid/ppo/pro", "mpc/ddpg/lin")


def _factor(label: str, scenario: str) -> float:
    """MSE of a trained configuration relative to its fixed start, on every seed.

    ``pid/ppo/exp``: 10 % lower on ``dos``, 20 % higher on ``fdi_strong``; ``pid/ppo/pro``:
    5 % lower everywhere; ``mpc/ddpg/lin``: equal, except a seed-dependent change on ``fdi``.
    """
    if label == "pid/ppo/exp":
        return {"dos": 0.9, "fdi_strong": 1.2}.get(scenario, 1.0)
    if label == "pid/ppo/pro":
        return 0.95
    return 1.0


def _mse(controller: str, label: str, scenario: str, seed: int) -> float:
    base = BASE_MSE[controller.split("/")[0]] * (1.0 + 0.1 * seed)  # a seed effect, paired
    base *= 1.0 + 0.05 * (IN_DIST + HELD_OUT).index(scenario)
    if label == "mpc/ddpg/lin" and scenario == "fdi":
        return base * (1.0 + (-0.1, 0.1, 0.0)[seed])  # zero mean: undecided
    return base * (_factor(label, scenario) if "/none" not in label else 1.0)


def _write_job(d: Path, controller: str, algo: str, reward: str, seed: int) -> None:
    name, _, tuning = controller.partition("_")
    (d / ".hydra").mkdir(parents=True)
    tune = f"  tuning: {tuning}\n" if tuning else ""
    (d / ".hydra" / "config.yaml").write_text(
        f"seed: {seed}\ncontroller:\n  name: {name}\n{tune}"
        f"algo:\n  name: {algo}\nreward:\n  name: {reward or 'exp'}\n"
    )
    (d / "eval").mkdir()
    label = report.config_label(controller, algo, reward)
    rows = {}
    for sc in IN_DIST + HELD_OUT:
        mse = _mse(controller, label, sc, seed)
        rows[sc] = {k: 1.0 for k in report.KPI_COLUMNS} | {
            "mse": mse,
            "iae": 10 * mse,
            "rei": 0.5 / (1 + mse),
            "train_time_s": 0.0 if algo == "none" else 5.0,
        }
    rows["all"] = {k: float(np.mean([rows[s][k] for s in IN_DIST])) for k in report.KPI_COLUMNS}
    rows["all_heldout"] = {
        k: float(np.mean([rows[s][k] for s in HELD_OUT])) for k in report.KPI_COLUMNS
    }
    with (d / "eval" / "kpis.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scenario", *report.KPI_COLUMNS])
        for sc, row in rows.items():
            w.writerow([sc, *(repr(row[k]) for k in report.KPI_COLUMNS)])
    off = 0.0 if algo == "none" else 0.02 * (1 + seed)  # RL: a small, visible change of y
    with (d / "eval" / "trajectories.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scenario", "episode", "k", "t", "r", "y", "attack"])
        for sc in IN_DIST + HELD_OUT:
            for k in range(N):
                r = 1.0 if k < 10 else 2.0
                y = r * (1 - math.exp(-k / 5)) + off
                w.writerow([sc, 0, k, k * 0.1, r, y, int(sc != "none" and 20 <= k < 30)])
    if algo != "none":
        (d / "train").mkdir()
        with (d / "train" / "curves.csv").open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["frames", "name", "value"])
            for fr in range(0, 1001, 250):
                for name, v in (
                    ("train/episode_return", -100 + fr / 10),
                    ("train/mse", 1.0 / (1 + fr)),
                    ("train/lr", 3e-4),
                    ("train/frames_per_s", 900.0),
                    ("train/loss_objective", 0.1),
                ):
                    w.writerow([fr, name, v])


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("figs")
    for n, label in enumerate((*TRAINED, "pid/none", "pid_simc/none", "mpc/none")):
        controller, algo, *reward = label.split("/")
        for s in SEEDS:
            _write_job(root / f"{n}_s{s}", controller, algo, reward[0] if reward else "", s)
    return root, report.build_report(root, n_boot=400)


def _paired(root: Path) -> dict[tuple[str, str, str], dict[str, str]]:
    with (root / "report" / "paired.csv").open(newline="") as f:
        return {(r["config"], r["comparison"], r["metric"]): r for r in csv.DictReader(f)}


def test_forest_draws_the_numbers_of_paired_csv(built):
    root, res = built
    paired = _paired(root)
    info = res.forest
    assert info is not None and info.path == root / "report" / "forest.png"
    assert info.path.stat().st_size > 0
    # one interval per trained configuration x (fixed start, strongest baseline) x scenario row
    rows = ("all", *IN_DIST, "all_heldout", *HELD_OUT)
    assert info.scenarios == rows  # in-distribution block first, each headed by its mean
    # RL-MPC's strongest baseline is its fixed start: drawn once
    assert len(info.points) == (2 * 2 + 1) * len(rows)
    drawn = set()
    for p in info.points:
        row = paired[(p.config, p.comparison, f"{p.scenario}.mse")]
        assert row["reference"] == p.reference and row["verdict"] == p.verdict
        ref = abs(float(row["reference_mean"]))
        assert p.rel_pct == float(row["rel_diff_pct"])
        assert p.lo_pct == pytest.approx(100 * float(row["diff_lo"]) / ref, rel=1e-12)
        assert p.hi_pct == pytest.approx(100 * float(row["diff_hi"]) / ref, rel=1e-12)
        assert p.heldout == (p.scenario in ("all_heldout", *HELD_OUT))
        drawn.add((p.config, p.comparison, f"{p.scenario}.mse"))
    expected = {
        k
        for k, r in paired.items()
        if k[2].endswith(".mse")
        and (
            k[1] == "fixed start" or (k[1] == "strongest baseline" and r["reference"] != "mpc/none")
        )
    }
    twice = paired[("mpc/ddpg/lin", "strongest baseline", "fdi.mse")]
    once = paired[("mpc/ddpg/lin", "fixed start", "fdi.mse")]
    assert {k: twice[k] for k in ("diff_lo", "diff_hi")} == {
        k: once[k] for k in ("diff_lo", "diff_hi")
    }
    assert drawn == expected  # every such row of paired.csv, and nothing else
    assert set(info.panels) == {
        ("RL-PID, PPO", "fixed start"),
        ("RL-PID, PPO", "strongest baseline"),
        ("RL-MPC, DDPG", "fixed start"),
    }


def test_forest_known_answers(built):
    _, res = built
    pts = {(p.config, p.comparison, p.scenario): p for p in res.forest.points}
    p = pts[("pid/ppo/exp", "fixed start", "dos")]
    assert p.rel_pct == pytest.approx(-10.0) and p.verdict == "better"
    assert p.lo_pct < -10.0 < p.hi_pct < 0.0  # 10 % on every seed; seeds differ in MSE
    assert pts[("pid/ppo/exp", "fixed start", "fdi_strong")].verdict == "worse"
    assert pts[("pid/ppo/exp", "fixed start", "none")].rel_pct == pytest.approx(0.0, abs=1e-9)
    # against the SIMC PID (MSE 0.4 vs the fixed PID's 0.5): 0.95 * 0.5 / 0.4 - 1
    s = pts[("pid/ppo/pro", "strongest baseline", "none")]
    assert s.reference == "pid_simc/none" and s.rel_pct == pytest.approx(100 * (0.95 * 1.25 - 1))
    u = pts[("mpc/ddpg/lin", "fixed start", "fdi")]
    assert u.verdict == "undecided" and u.lo_pct < 0 < u.hi_pct


def test_kpis_md_shows_the_forest_plot(built):
    root, _ = built
    md = (root / "report" / "kpis.md").read_text()
    assert "![forest plot](forest.png)" in md
    # the headline table keeps its three metrics; the per-scenario rows are the figure's
    head = md.split("## Does learning help?")[1].split("\n## ")[0]
    assert "Δ all.mse" in head and "Δ dos.mse" not in head
    assert not (root / "report" / "error_bars.png").exists()


def test_radar_is_the_change_against_the_fixed_start(built):
    root, res = built
    info = res.radars["pid_ppo"]
    assert info.reference == "pid/none" and list(info.series) == ["exp", "pro"]
    with (root / "report" / "kpis.csv").open(newline="") as f:
        tab = {
            r["config"]: {k: float(r[f"{k}_mean"]) for k in report.RADAR_KPIS}
            for r in csv.DictReader(f)
            if r["scenario"] == "all"
        }
    want = relative_to(tab, "pid/none", report.RADAR_KPIS)
    for reward, label in (("exp", "pid/ppo/exp"), ("pro", "pid/ppo/pro")):
        assert info.series[reward] == pytest.approx([want[label][k] for k in report.RADAR_KPIS])
    mse = info.axis_labels.index("MSE ↓")
    assert info.series["pro"][mse] == pytest.approx(5.0)  # 5 % lower MSE: 5 % outward
    train = info.axis_labels.index("T_train [s] ↓")
    assert info.series["pro"][train] == -math.inf  # 5 s against none: beyond the edge
    assert info.limit == 5.0  # the smallest extent holding every finite change


def test_relative_to_orientation_zero_and_nan():
    tab = {
        "f": {"mse": 2.0, "rei": 0.5, "train_time_s": 0.0, "cpu_pct": math.nan},
        "a": {"mse": 1.0, "rei": 0.6, "train_time_s": 3.0, "cpu_pct": 40.0},
    }
    keys = ("mse", "rei", "train_time_s", "cpu_pct")
    rel = relative_to(tab, "f", keys)
    assert [rel["f"][k] for k in keys[:3]] == [0.0, 0.0, 0.0] and math.isnan(rel["f"]["cpu_pct"])
    assert rel["a"]["mse"] == pytest.approx(50.0)  # halved, lower is better: +50 %
    assert rel["a"]["rei"] == pytest.approx(20.0)
    assert rel["a"]["train_time_s"] == -math.inf and math.isnan(rel["a"]["cpu_pct"])
    with pytest.raises(KeyError, match="'g'"):
        relative_to(tab, "g", keys)
    assert rp.radar_limit([3.0, -4.9, math.inf]) == 5.0 and rp.radar_limit([70.0]) == 50.0


def test_response_styles_tell_every_line_apart(built):
    _, res = built
    info = res.response
    styles = info.styles
    pairs = [(st["color"], repr(st["ls"])) for st in styles.values()]
    assert len(set(pairs)) == len(pairs)  # the reference and every controller
    colors = [st["color"] for st in styles.values()]
    assert len(set(colors)) == len(colors)  # no colour twice either
    ref = styles[rp.REFERENCE_LABEL]
    assert all(st["color"] != ref["color"] for k, st in styles.items() if k != rp.REFERENCE_LABEL)
    labels = set(styles) - {rp.REFERENCE_LABEL}
    # the best RL-MPC and RL-PID, their fixed starts and the SIMC PID, on one seed each
    assert {lab.split(" (seed")[0] for lab in labels} == {
        "mpc/ddpg/lin",
        res.best_rl_pid,
        "pid/none",
        "pid_simc/none",
        "mpc/none",
    }
    assert res.best_rl_pid == "pid/ppo/pro"
    for sc in (*IN_DIST, *HELD_OUT):
        assert sorted(info.diffs[sc]) == sorted(
            [lab for lab in labels if lab.startswith(("mpc/ddpg/lin ", "pid/ppo/pro "))]
        )
    # a difference panel compares the same seed: the RL trace and its fixed start agree
    rl = next(lab for lab in labels if lab.startswith("pid/ppo/pro "))
    assert f"pid/none (seed {rl.split('seed ')[1]}" in labels


def test_response_styles_rename_what_would_look_alike():
    tr = [
        rp.Trace("a", "pid_simc", {}),
        rp.Trace("b", "pid_simc", {}),  # the same registered style twice
        rp.Trace("c", "rl", {}),
    ]
    styles = rp.response_styles(tr)
    assert styles["a"]["color"] == "black" and styles["a"]["ls"] == "--"
    assert styles["b"]["color"] not in ("black", styles["c"]["color"])
    assert len({(s["color"], repr(s["ls"])) for s in styles.values()}) == 4


def test_training_curves_are_return_and_tracking_error_in_words(built):
    root, res = built
    panels = res.training["pid_ppo"]
    assert list(panels) == ["train/episode_return", "train/mse"]  # no lr, fps or losses
    titles = [title for title, _ in panels.values()]
    assert titles == ["Return of the training episodes", "Tracking error of the training steps"]
    assert all("/" not in t and "_" not in t for t in titles)
    assert all(series == ["exp", "pro"] for _, series in panels.values())
    assert (root / "report" / "training_curves_pid_ppo.png").is_file()
