"""Evaluate-only runs (``cps-bench evaluate <job dir> [overrides]``)."""

from __future__ import annotations

import csv
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from omegaconf import OmegaConf

from cps_bench import run
from cps_bench.config.schema import compose
from cps_bench.records.jobs import read_state
from cps_bench.runner import reevaluate
from tests.stores import fresh_store

REPO = Path(__file__).resolve().parents[2]
SMALL = ["eval.scenarios=[none,fdi]", "eval.heldout=[fdi_act]", "eval.timing_steps=10"]
MEASURED = {"step_time_max_ms", "step_time_mean_ms", "step_time_p99_ms"}  # wall-clock times


def _job(root: Path, name: str, overrides: list[str]) -> Path:
    """A job directory as ``python -m cps_bench.run`` leaves it (``.hydra`` as Hydra writes it)."""
    job = root / name
    (job / ".hydra").mkdir(parents=True)
    dcfg = compose(overrides)
    (job / ".hydra" / "config.yaml").write_text(OmegaConf.to_yaml(dcfg))
    (job / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(overrides))
    run.execute(dcfg, job)
    return job


@pytest.fixture(scope="module")
def jobs(tmp_path_factory):
    root = tmp_path_factory.mktemp("reeval")
    uri = fresh_store(root)
    common = [*SMALL, f"tracking.uri={uri}", "debug=smoke"]
    trained = _job(root, "pid_ppo", ["controller=pid", "algo=ppo", *common])
    fixed = _job(root, "pid_none", ["controller=pid", "algo=none", *common])
    return root, uri, trained, fixed


def _kpis(job: Path) -> dict[str, dict[str, str]]:
    with (job / "eval" / "kpis.csv").open() as f:
        return {r["scenario"]: r for r in csv.DictReader(f)}


def _differing(a: dict, b: dict) -> set[str]:
    assert a.keys() == b.keys()
    return {k for sc in a for k in a[sc] if a[sc][k] != b[sc][k]}


def test_no_overrides_reproduces_the_trained_evaluation(jobs):
    root, _, trained, _ = jobs
    out = reevaluate.reevaluate(trained, [], root / "re_trained", say=lambda m: None)
    assert _differing(_kpis(trained), _kpis(out)) <= MEASURED  # every KPI bit for bit
    traj = (trained / "eval" / "trajectories.csv").read_bytes()
    assert (out / "eval" / "trajectories.csv").read_bytes() == traj
    assert (out / "policy.pt").read_bytes() == (trained / "policy.pt").read_bytes()


def test_an_override_changes_the_numbers_and_the_run_is_tagged(jobs):
    from mlflow.tracking import MlflowClient

    root, uri, trained, _ = jobs
    out = reevaluate.reevaluate(trained, ["attack.bias=1.0"], root / "re_bias", say=lambda m: None)
    before, after = _kpis(trained), _kpis(out)
    assert after["none"]["mse"] == before["none"]["mse"]  # the attack-free scenario is the same
    assert float(after["fdi"]["mse"]) > float(before["fdi"]["mse"])  # twice the bias
    assert after["fdi_act"]["mse"] != before["fdi_act"]["mse"]
    src = read_state(trained)["run_id"]
    client = MlflowClient(uri)
    state = read_state(out)
    tags = client.get_run(state["run_id"]).data.tags
    assert tags["source_run_id"] == src and tags["source_job_dir"] == str(trained.resolve())
    assert tags["reeval_overrides"] == "attack.bias=1.0"
    assert tags["mlflow.runName"] == "pid__ppo__lya__s0__reeval"
    cfg = yaml.safe_load((out / ".hydra" / "config.yaml").read_text())
    assert cfg["attack"]["bias"] == 1.0 and cfg["algo"]["name"] == "ppo"


def test_a_baseline_is_re_evaluated_too(jobs):
    root, _, _, fixed = jobs
    out = reevaluate.reevaluate(fixed, [], root / "re_fixed", say=lambda m: None)
    assert _differing(_kpis(fixed), _kpis(out)) <= MEASURED | {"cpu_pct"}
    lossy = reevaluate.reevaluate(fixed, ["channel.p_drop=0.6"], root / "re_drop", say=print)
    assert _kpis(lossy)["none"]["mse"] != _kpis(fixed)["none"]["mse"]
    assert (lossy / ".hydra" / "config.yaml").is_file()  # a job directory of its own


@pytest.mark.slow
def test_a_re_evaluation_can_be_re_evaluated(jobs):
    root, _, _, fixed = jobs
    lossy = reevaluate.reevaluate(fixed, ["channel.p_drop=0.6"], root / "re_d", say=print)
    again = reevaluate.reevaluate(lossy, [], root / "re_d_again", say=lambda m: None)
    assert _differing(_kpis(lossy), _kpis(again)) <= MEASURED | {"cpu_pct"}


def _error(argv: list[str], capsys) -> str:
    with pytest.raises(SystemExit) as exc:
        reevaluate.cli(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    return err.strip()


def test_bad_input_is_one_line(jobs, tmp_path, capsys):
    root, _, trained, _ = jobs
    assert _error([str(tmp_path / "nope")], capsys) == (
        f"error: job_dir={tmp_path / 'nope'} is not allowed: not a directory"
    )
    assert _error([str(tmp_path)], capsys) == (
        f"error: job_dir={tmp_path} is not allowed: not a job directory (no .hydra/config.yaml)"
    )
    no_policy = tmp_path / "no_policy"
    shutil.copytree(trained / ".hydra", no_policy / ".hydra")
    assert _error([str(no_policy)], capsys) == (
        f"error: job_dir={no_policy} is not allowed: no policy.pt (a trained algo=ppo job's policy)"
    )
    assert _error([str(trained), "plant.Ts=0"], capsys) == (
        "error: plant.Ts=0.0 is not allowed: must be > 0"
    )
    assert _error([str(trained), "plant.nope=1"], capsys).startswith(
        "error: plant.nope is not a configuration key"
    )
    assert _error([str(trained), "controller=pid"], capsys).startswith(
        "error: controller=pid is not allowed: an evaluate-only run scores the source job's "
        "controller"
    )
    assert _error([str(trained), "detector=cusum"], capsys).startswith(
        "error: overrides= is not allowed: the policy observes 9 normalised features, this "
        "config gives 11"
    )
    assert _error([], capsys).startswith("error: job_dir= is not allowed")
    assert not list(root.glob("outputs"))  # nothing written


@pytest.mark.slow
def test_module_entry_point(tmp_path):
    env = {**os.environ, "CI": "true"}
    proc = subprocess.run(
        [sys.executable, "-m", "cps_bench.runner.reevaluate", str(tmp_path)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip() == (
        f"error: job_dir={tmp_path} is not allowed: not a job directory (no .hydra/config.yaml)"
    )


@pytest.mark.slow
def test_a_detector_keeps_its_calibration(jobs):
    root, uri, _, _ = jobs
    common = [*SMALL, f"tracking.uri={uri}", "debug=smoke", "detector.calib_episodes=4"]
    job = _job(root, "mpc_cusum", ["controller=mpc", "detector=cusum", *common])
    out = reevaluate.reevaluate(job, [], root / "re_cusum", say=lambda m: None)
    cal = "detector_calibration.json"
    assert (out / cal).read_text() == (job / cal).read_text()
    assert _differing(_kpis(job), _kpis(out)) <= MEASURED | {"cpu_pct"}
    assert _kpis(out)["fdi"]["det_rate"] == _kpis(job)["fdi"]["det_rate"] != "nan"


@pytest.mark.parametrize(
    ("override", "key", "instead"),
    [
        ("attack=replay", "attack=replay", "eval.scenarios=[...]"),
        ("attack.name=fdi", "attack.name=fdi", "eval.heldout=[...]"),
        ("+attack.name=fdi", "attack.name=fdi", "eval.scenarios=[...]"),
        ("algo.lr=0.1", "algo.lr=0.1", "cps-bench run"),
        ("controller=mpc", "controller=mpc", "cps-bench run"),
        ("seed=3", "seed=3", "eval.seed_offset="),
        ("train.total_frames=10", "train.total_frames=10", "does not train"),
        ("reward=exp", "reward=exp", "does not train"),
        ("debug=smoke", "debug=smoke", "eval.episodes="),
        ("hydra.run.dir=x", "hydra.run.dir=x", "--out DIR"),
        ("attack.bias_range=[0.1,0.2]", "attack.bias_range=[0.1,0.2]", "magnitudes=random"),
    ],
)
def test_an_override_it_cannot_honour_is_refused(jobs, capsys, override, key, instead):
    root, _, trained, _ = jobs
    err = _error(
        [str(trained), "eval.episodes=1", override, "--out", str(root / "refused")], capsys
    )
    assert err.startswith(f"error: {key} is not allowed: ") and instead in err, err
    assert not (root / "refused").exists()  # stopped before any work


def test_an_honoured_override_runs_and_is_compared_with_the_source(jobs, capsys):
    root, _, trained, _ = jobs
    out = root / "re_fdi"
    reevaluate.cli(
        [str(trained), "eval.scenarios=[fdi]", "eval.heldout=[fdi_act]", "--out", str(out)]
    )
    printed = capsys.readouterr().out
    assert set(_kpis(out)) == {"fdi", "all", "fdi_act", "all_heldout"}
    for sc in ("fdi", "fdi_act"):  # the same policy on the same draws: the same numbers
        assert _kpis(out)[sc]["mse"] == _kpis(trained)[sc]["mse"]
    table = printed.split("[cps_bench] against the source run", 1)[1].split("[cps_bench]")[0]
    table = table.splitlines()[1:]
    lines = {ln.split()[0]: ln.split() for ln in table if ln and not ln.startswith("(")}
    assert set(lines) == {"scenario", "fdi", "fdi_act", "all_heldout"}  # all: over other ones
    assert lines["fdi"][3] == lines["fdi_act"][3] == "+0.0%"
    assert "(not compared: all:" in table[-1]


def test_the_kpis_are_printed_beside_the_source_with_the_change(jobs):
    root, _, trained, _ = jobs
    said: list[str] = []
    out = reevaluate.reevaluate(trained, ["attack.bias=1.5"], root / "re_b15", say=said.append)
    table = next(m for m in said if m.startswith("[cps_bench] against the source run"))
    rows = {ln.split()[0]: ln.split() for ln in table.splitlines()[2:]}
    assert set(rows) == {"none", "fdi", "all", "fdi_act", "all_heldout"}
    before, after = _kpis(trained), _kpis(out)
    for sc, cells in rows.items():
        for i, k in enumerate(reevaluate.COMPARED):
            src, now, change = cells[1 + 3 * i : 4 + 3 * i]
            b, a = float(before[sc][k]), float(after[sc][k])
            assert float(src) == pytest.approx(b, rel=1e-3, abs=1e-12)
            assert float(now) == pytest.approx(a, rel=1e-3, abs=1e-12)
            if b != 0 and np.isfinite(a) and np.isfinite(b):
                assert change == f"{100 * (a - b) / abs(b):+.1f}%"
    assert rows["none"][3] == "+0.0%" and float(rows["fdi"][3].rstrip("%")) > 0
