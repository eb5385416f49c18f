"""The magnitude ladder (``eval.magnitudes``): its rows, its config errors, the report's curves."""

from __future__ import annotations

import csv
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from cps_bench.config import scenarios
from cps_bench.config.schema import ConfigError, load
from cps_bench.evaluation.evaluate import evaluate, evaluate_seeds, run_scenario, write_kpis
from cps_bench.report import build as report
from cps_bench.report import robustness as report_robustness
from cps_bench.report.robustness import doubling_magnitude
from cps_bench.runner.cli import precheck

TIMING = {"step_time_max_ms", "step_time_mean_ms", "step_time_p99_ms", "cpu_pct"}
CHEAP = [
    "episode.steps=100",
    "kpi.post_delay=0.5",
    "eval.episodes=3",
    "eval.scenarios=[none,noise,fdi,drift]",
    "eval.heldout=[replay,fdi_strong,dos_act,fdi_act]",
    "eval.timing_steps=5",
    "controller=pid",
    "algo=none",
]


def _same(a: dict, b: dict) -> bool:
    """Two kpis.csv rows equal in every KPI but the measured timing ones (NaN equals NaN)."""
    keys = set(a) - TIMING - {"scenario"}
    assert keys == set(b) - TIMING - {"scenario"}
    return all(a[k] == b[k] or (math.isnan(a[k]) and math.isnan(b[k])) for k in keys)


# --------------------------------------------------------------------------- names, configs


def test_rung_names_round_trip():
    assert scenarios.rung_name("fdi", 2.0) == "fdi@2x"
    assert scenarios.rung_name("drift_act", 0.25) == "drift_act@0.25x"
    assert scenarios.parse_rung("drift_act@0.25x") == ("drift_act", 0.25)
    assert scenarios.parse_rung("fdi_act_4x") == ("fdi_act", 4.0)  # as an MLflow key keeps it
    for name in ("fdi", "all_heldout", "noise_act", "fdi_long", "x", "fdi@x", "fdi@-1x"):
        assert scenarios.parse_rung(name) == (name, None)


def test_a_rung_scales_the_magnitude_and_its_range():
    cfg = load(["eval.magnitudes=[0.5,2]"])
    fdi = scenarios.scenario_config(cfg, "fdi@2x")
    assert fdi.attack.name == "fdi" and fdi.attack.bias == 2 * cfg.attack.bias == 1.0
    assert fdi.attack.bias_range == [2 * x for x in cfg.attack.bias_range]
    assert fdi.eval.magnitudes is None and fdi.eval.heldout == []
    # a held-out scenario's own magnitude is the one scaled: fdi_strong's bias is 1.0
    assert scenarios.scenario_config(cfg, "fdi_strong@0.5x").attack.bias == 0.5
    act = scenarios.scenario_config(cfg, "drift_act@0.5x").attack
    assert act.target == "actuator" and act.rate == 0.5 * cfg.attack.rate
    assert scenarios.scenario_config(cfg, "noise@2x").attack.gain == 2 * cfg.attack.gain
    assert scenarios.scenario_config(cfg, "covert@0.5x").attack.covert_bias == 0.5
    assert scenarios.scenario_config(cfg, "stealthy@2x").attack.stealthy_bias == 2.0
    rungs, skipped = scenarios.ladder(cfg, ["none", "fdi", "dos", "replay", "dos_act", "drift"])
    assert rungs == ["fdi@0.5x", "fdi@2x", "drift@0.5x", "drift@2x"]
    assert skipped == ["none", "dos", "replay", "dos_act"]
    with pytest.raises(ValueError, match="dos has no magnitude"):
        scenarios.scenario_config(cfg, "dos@2x")


def test_the_scaled_magnitude_reaches_the_attack():
    """On an ideal channel the measurement is the output plus the attack: ``fdi@3x`` adds
    3 x 0.5 inside each episode's window, ``drift@0.5x`` a ramp of 0.5 x 0.1 per second."""
    cfg = load([*CHEAP, "channel=ideal", "eval.magnitudes=[0.5,3]"])
    seed = cfg.seed + cfg.eval.seed_offset
    for name, want in (
        ("fdi@3x", lambda k, k_a: np.full(k.shape, 1.5)),
        ("drift@0.5x", lambda k, k_a: 0.05 * (k - k_a) * cfg.plant.Ts),
    ):
        res = run_scenario(cfg, name, policy=None, norm_state=None, seed=seed)
        a = res.arrays
        k = np.arange(a["y"].shape[1])
        for e in range(a["y"].shape[0]):
            k_a, k_b = int(a["k_a"][e]), int(a["k_b"][e])
            inside = (k >= k_a) & (k < k_b)
            dev = a["y_meas"][e] - a["y"][e]
            assert np.allclose(dev[inside], want(k[inside], k_a), atol=1e-6), name
            assert np.all(dev[~inside] == 0.0), name
            assert np.all(a["attack"][e][inside] == 1) and np.all(a["attack"][e][~inside] == 0)


# --------------------------------------------------------------------------- the rows


@pytest.fixture(scope="module")
def runs():
    plain = evaluate(load(CHEAP))
    laddered = evaluate(load([*CHEAP, "eval.magnitudes=[0.5,1,2]"]))
    return plain, laddered


def test_without_a_ladder_the_rows_are_unchanged_and_rungs_follow(runs, tmp_path):
    plain, laddered = runs
    n = len(plain.rows)
    names = [r["scenario"] for r in laddered.rows]
    assert names[:n] == [r["scenario"] for r in plain.rows]
    assert all(_same(a, b) for a, b in zip(plain.rows, laddered.rows[:n], strict=False))
    assert names[n:] == [
        scenarios.rung_name(sc, m)
        for sc in ("noise", "fdi", "drift", "fdi_strong", "fdi_act")  # not none, replay, dos_act
        for m in (0.5, 1, 2)
    ]
    assert [r.scenario for r in laddered.scenarios] == [r.scenario for r in plain.scenarios]
    assert len(laddered.rungs) == len(names) - n and all(not r.arrays for r in laddered.rungs)
    # kpis.csv carries the rungs as rows of their own, after all and all_heldout
    with write_kpis(laddered, tmp_path).open(newline="") as f:
        written = [row["scenario"] for row in csv.DictReader(f)]
    assert written == names and written.index("all_heldout") == n - 1


def test_rung_one_is_the_nominal_scenario_and_the_draws_are_paired(runs):
    _, ev = runs
    rows = {r["scenario"]: r for r in ev.rows}
    for sc in ("noise", "fdi", "drift", "fdi_strong", "fdi_act"):
        assert _same(rows[f"{sc}@1x"], rows[sc]), sc
    # fdi at twice its bias 0.5 is fdi_strong (bias 1.0) on the same draws, and back
    assert _same(rows["fdi@2x"], rows["fdi_strong"])
    assert _same(rows["fdi_strong@0.5x"], rows["fdi"])
    # the magnitude acts: a larger bias costs more tracking
    assert rows["fdi@0.5x"]["mse"] < rows["fdi"]["mse"] < rows["fdi@2x"]["mse"]


@pytest.mark.slow
def test_seed_sets_give_each_seeds_ladder():
    cfg = load([*CHEAP, "eval.magnitudes=[0.5,2]", "eval.heldout=[fdi_act]"])
    got = evaluate_seeds(cfg, [0, 3])
    for k, s in enumerate((0, 3)):
        want = evaluate(replace(cfg, seed=s))
        assert [r["scenario"] for r in got[k].rows] == [r["scenario"] for r in want.rows]
        assert all(_same(a, b) for a, b in zip(got[k].rows, want.rows, strict=True))


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("value", "words"),
    [
        ("[0.5,0,2]", "a list of positive numbers"),
        ("[-1]", "a list of positive numbers"),
        ("[a,1]", "a list of positive numbers"),
        ("2", "a list of positive numbers"),
        ("[true]", "a list of positive numbers"),
        ("[inf]", "a list of positive numbers"),
        ("[[1]]", "a list of positive numbers"),
        ("[1,2,1]", "lists a magnitude twice"),
    ],
)
def test_bad_ladder_names_the_key(value, words):
    with pytest.raises(ConfigError) as exc:
        load([f"eval.magnitudes={value}"])
    msg = str(exc.value)
    assert exc.value.key == "eval.magnitudes" and msg.startswith("eval.magnitudes=")
    assert words in msg and "\n" not in msg
    assert precheck([f"eval.magnitudes={value}"]).startswith("eval.magnitudes=")


def test_no_ladder_is_none():
    assert load([]).eval.magnitudes is None
    assert load(["eval.magnitudes=[]"]).eval.magnitudes is None
    assert load(["eval.magnitudes=[1,4]"]).eval.magnitudes == [1.0, 4.0]


@pytest.mark.slow  # a command line in a subprocess
def test_bad_ladder_on_the_command_line_exits_2(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "cps_bench.run", "eval.magnitudes=[0.5,-2]",
         f"hydra.run.dir={tmp_path}/job", f"tracking.uri=sqlite:///{tmp_path}/m.db"],
        capture_output=True, text=True, cwd=Path(__file__).resolve().parents[2], timeout=300,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: eval.magnitudes="), lines
    assert not (tmp_path / "job").exists()


# --------------------------------------------------------------------------- doubling


def test_doubling_magnitude_by_hand():
    ladder = [0.25, 0.5, 1.0, 2.0, 4.0]
    # 2 x 1.0 is crossed between 1 (1.6) and 2 (2.4): 1 + (2 - 1.6) / (2.4 - 1.6) = 1.5
    assert doubling_magnitude(ladder, [1.0, 1.2, 1.6, 2.4, 3.0], 1.0) == (1.5, "interpolated")
    # the first crossing counts; the order of the rungs does not
    # (0.25: 1.0, 0.5: 5.0, then below 2 again): 0.25 + 0.25 (2 - 1) / (5 - 1)
    m, how = doubling_magnitude(ladder[::-1], [1.0, 5.0, 1.5, 1.2, 1.1][::-1], 1.0)
    assert how == "interpolated" and m == pytest.approx(0.3125)
    assert doubling_magnitude(ladder, [2.5, 3, 4, 5, 6], 1.0) == (0.25, "at_or_below_ladder")
    m, how = doubling_magnitude(ladder, [1.0, 1.1, 1.2, 1.3, 1.99], 1.0)
    assert how == "beyond_ladder" and math.isnan(m)
    m, how = doubling_magnitude(ladder, [1.0, 1.1, math.nan, 3.0, 4.0], 1.0)
    assert how == "interpolated" and m == pytest.approx(0.5 + 1.5 * (0.9 / 1.9))
    assert doubling_magnitude(ladder, [1, 2, 3, 4, 5], math.nan)[1] == "no_none_row"


# --------------------------------------------------------------------------- the report

LADDER = (0.5, 1.0, 2.0, 4.0)
# MSE of fdi at each rung (x the attack-free 1.0 of the baseline), per configuration
FDI = {"mpc/none": (1.2, 1.5, 2.5, 4.0), "mpc/ppo/exp": (1.1, 1.2, 1.5, 1.8)}


def _job(d: Path, controller: str, algo: str, seed: int) -> None:
    (d / ".hydra").mkdir(parents=True)
    (d / ".hydra" / "config.yaml").write_text(
        f"seed: {seed}\ncontroller:\n  name: {controller}\nalgo:\n  name: {algo}\n"
        "reward:\n  name: exp\n"
    )
    (d / "eval").mkdir()
    label = report.config_label(controller, algo, "" if algo == "none" else "exp")
    shift = 0.1 * seed  # seed 0 and 2: the mean is the value + 0.1
    rows = [("none", 1.0 + shift, 0.5), ("fdi", FDI[label][1] + shift, 0.4)]
    rows.append(("all", 1.0 + shift, 0.5))
    rows += [
        (f"fdi@{m:g}x", v + shift, 0.5 - 0.05 * i)
        for i, (m, v) in enumerate(zip(LADDER, FDI[label]))
    ]
    rows.append(("dos", 1.3, 0.3))  # no magnitude: no rungs
    with (d / "eval" / "kpis.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scenario", *report.KPI_COLUMNS])
        for sc, mse, rei in rows:
            vals = {k: 1.0 for k in report.KPI_COLUMNS} | {"mse": mse, "rei": rei}
            w.writerow([sc, *(repr(vals[k]) for k in report.KPI_COLUMNS)])


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("ladder_sweep")
    for controller, algo in (("mpc", "none"), ("mpc", "ppo")):
        for seed in (0, 2):
            _job(root / f"{controller}_{algo}_{seed}", controller, algo, seed)
    return root, report.build_report(root, n_boot=200)


def test_report_doubling_table_and_csv(built):
    root, res = built
    out = res.out_dir
    with (out / "robustness.csv").open(newline="") as f:
        rows = {r["config"]: r for r in csv.DictReader(f)}
    assert set(rows) == {"mpc/none", "mpc/ppo/exp"}
    base = rows["mpc/none"]
    assert base["scenario"] == "fdi" and base["magnitudes"] == "0.5;1;2;4"
    # attack-free 1.1 (mean of 1.0 and 1.2): 2.2 is crossed between 1 (1.6) and 2 (2.6)
    assert float(base["mse_none"]) == pytest.approx(1.1)
    assert base["doubling"] == "interpolated"
    assert float(base["doubling_magnitude"]) == pytest.approx(1 + (2.2 - 1.6) / (2.6 - 1.6))
    assert rows["mpc/ppo/exp"]["doubling"] == "beyond_ladder"  # 1.9 < 2.2 at 4x
    md = (out / "kpis.md").read_text()
    assert "## Robustness: the magnitude at which MSE doubles" in md
    assert "| `mpc/none` | 1.1 | 1.6× |" in md
    assert "| `mpc/ppo/exp` | 1.1 | > 4× (beyond the ladder) |" in md
    # the rungs stay out of the other tables of the report
    with (out / "kpis.csv").open(newline="") as f:
        scen = {r["scenario"] for r in csv.DictReader(f)}
    assert scen == {"all", "none", "fdi", "dos"}
    assert "### fdi@2x" not in md and "### fdi" in md


def test_report_curves_with_ci_and_paired_difference(built):
    _, res = built
    out = res.out_dir
    with (out / "robustness_curves.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    got = {(r["config"], float(r["magnitude"])): r for r in rows}
    assert len(rows) == 8 and {r["scenario"] for r in rows} == {"fdi"}
    r = got[("mpc/none", 2.0)]
    assert float(r["mse_mean"]) == pytest.approx(2.6) and r["n_seeds"] == "2"
    assert float(r["mse_lo"]) == pytest.approx(2.5) and float(r["mse_hi"]) == pytest.approx(2.7)
    assert float(r["rei_mean"]) == pytest.approx(0.4) and r["reference"] == ""
    assert math.isnan(float(r["dmse_mean"]))
    t = got[("mpc/ppo/exp", 4.0)]
    assert t["reference"] == "mpc/none"
    # paired over seeds 0 and 2: (1.8 - 4.0) both times
    assert float(t["dmse_mean"]) == pytest.approx(-2.2)
    assert float(t["dmse_lo"]) == pytest.approx(-2.2) and float(t["dmse_hi"]) == pytest.approx(-2.2)
    assert float(t["drei_mean"]) == pytest.approx(0.0)
    png = out / "robustness_fdi.png"
    assert png.is_file() and png.stat().st_size > 1000 and png in res.files


def test_report_without_rungs_has_no_robustness_part(tmp_path):
    d = tmp_path / "job"
    _job(d, "mpc", "none", 0)
    text = (d / "eval" / "kpis.csv").read_text().splitlines()
    (d / "eval" / "kpis.csv").write_text("\n".join(ln for ln in text if "@" not in ln) + "\n")
    res = report.build_report(tmp_path, n_boot=50)
    assert not list(res.out_dir.glob("robustness*"))
    assert "Robustness" not in (res.out_dir / "kpis.md").read_text()
    assert report_robustness.ladders(report.group_jobs([report.load_job(d)])) == {}
