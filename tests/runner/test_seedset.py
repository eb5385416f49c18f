"""Seed sets (``seeds=[...]``): one job, one directory, MLflow run and config hash per seed."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import yaml
from omegaconf import OmegaConf

from cps_bench import run
from cps_bench.config.registry import seed_label
from cps_bench.config.schema import ConfigError, compose, to_object
from cps_bench.records import jobs
from cps_bench.report.build import find_job_dirs, load_job
from cps_bench.runner import seedset
from cps_bench.runner.sweep import job_dirs
from tests.runner.test_reevaluate import _differing, _kpis
from tests.stores import fresh_store

SMALL = ["eval.scenarios=[none,fdi]", "eval.heldout=[fdi_act]", "eval.timing_steps=10"]
MEASURED = {"step_time_max_ms", "step_time_mean_ms", "step_time_p99_ms", "cpu_pct"}


def _job(root: Path, name: str, overrides: list[str]) -> Path:
    """A job directory as ``python -m cps_bench.run`` leaves it (``.hydra`` as Hydra writes it)."""
    job = root / name
    (job / ".hydra").mkdir(parents=True)
    dcfg = compose(overrides)
    (job / ".hydra" / "config.yaml").write_text(OmegaConf.to_yaml(dcfg))
    (job / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(overrides))
    if seedset.is_set(dcfg):
        seedset.execute_set(dcfg, job)
    else:
        run.execute(dcfg, job)
    return job


@pytest.fixture(scope="module")
def pid_set(tmp_path_factory):
    """A fixed-PID seed set of seeds 3 and 1, and the single-seed jobs of both seeds."""
    root = tmp_path_factory.mktemp("seedset")
    uri = fresh_store(root)
    common = ["controller=pid", "algo=none", *SMALL, f"tracking.uri={uri}", "debug=smoke"]
    the_set = _job(root, "set", [*common, "seeds=[3,1]"])
    singles = {s: _job(root, f"single{s}", [*common, f"seed={s}"]) for s in (3, 1)}
    return root, uri, the_set, singles


def test_seed_label():
    assert seed_label(3) == "s3"
    assert seed_label(0, [0, 1, 2, 3, 4]) == "s0-4"
    assert seed_label(0, [1, 5]) == "s1_5"
    assert seed_label(0, [7]) == "s7"


def test_bad_seeds_are_one_line_errors():
    for bad, msg in (
        ("seeds=[0,0]", "must not repeat a seed"),
        ("seeds=[]", "null or a list of non-negative integers"),
        ("seeds=[-2]", "null or a list of non-negative integers"),
    ):
        with pytest.raises(ConfigError, match=msg):
            to_object(compose([bad]))
    with pytest.raises(ConfigError, match="^seeds=.*not with detector=cusum"):
        to_object(compose(["seeds=[0,1]", "detector=cusum"]))


def test_member_overrides_and_config():
    ov = ["controller=pid", "seeds=[0,1]", "seed=9", "+x.y=1"]
    assert seedset.member_overrides(ov, 1) == ["controller=pid", "+x.y=1", "seed=1"]
    dcfg = compose(["seeds=[4,2]"])
    m = seedset.member_config(dcfg, 2)
    assert m.seed == 2 and m.seeds is None and dcfg.seeds == [4, 2]
    # a member's config hash is the single-seed job's
    assert jobs.config_hash(m) == jobs.config_hash(compose(["seed=2"]))


def test_each_seed_is_its_single_seed_job(pid_set):
    root, uri, the_set, singles = pid_set
    state = jobs.read_state(the_set)
    assert state["status"] == "FINISHED" and state["members"] == ["seed_3", "seed_1"]
    for s, single in singles.items():
        member = the_set / f"seed_{s}"
        assert _differing(_kpis(member), _kpis(single)) <= MEASURED
        mst, sst = jobs.read_state(member), jobs.read_state(single)
        assert mst["status"] == "FINISHED" and mst["config_hash"] == sst["config_hash"]
        assert mst["name"] == sst["name"] == f"pid__none__lya__s{s}"
        cfg = yaml.safe_load((member / ".hydra" / "config.yaml").read_text())
        assert cfg["seed"] == s and cfg["seeds"] is None
        assert (member / "eval" / "trajectories.csv").read_bytes() == (
            single / "eval" / "trajectories.csv"
        ).read_bytes()
        timing = json.loads((member / "timing.json").read_text())
        assert timing["set_seeds"] == 2
        assert timing["wall_time_s"] == pytest.approx(timing["set_wall_time_s"] / 2)


def test_one_mlflow_run_per_seed_with_the_single_seed_params(pid_set):
    from mlflow.tracking import MlflowClient

    root, uri, the_set, singles = pid_set
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name("cps_bench")
    runs = {r.info.run_id: r for r in client.search_runs([exp.experiment_id])}
    for s, single in singles.items():
        m_run = runs[jobs.read_state(the_set / f"seed_{s}")["run_id"]]
        s_run = runs[jobs.read_state(single)["run_id"]]
        assert m_run.info.status == "FINISHED"
        assert m_run.data.params == s_run.data.params
        assert m_run.data.tags["config_hash"] == s_run.data.tags["config_hash"]
        assert m_run.data.tags["seed_set"] == "set"
        assert m_run.data.metrics["kpi/all/mse"] == s_run.data.metrics["kpi/all/mse"]


def test_report_and_sweep_see_the_seeds_not_the_set(pid_set):
    root, _, the_set, _ = pid_set
    found = find_job_dirs(root)
    assert the_set not in found
    assert {the_set / "seed_3", the_set / "seed_1"} <= set(found)
    assert load_job(the_set / "seed_1").seed == 1
    dirs = job_dirs(root)  # what the sweep's summary and failed-job check go through
    assert the_set not in dirs and {the_set / "seed_3", the_set / "seed_1"} <= set(dirs)
    states = jobs.run_states(root)
    assert {"set/seed_3", "set/seed_1"} <= states.keys() and "set" not in states


def test_a_set_run_again_skips_the_finished_seeds(pid_set, tmp_path):
    root, uri, the_set, _ = pid_set
    dcfg = compose(["seeds=[3,1]", "controller=pid", "algo=none", *SMALL,
                    f"tracking.uri={uri}", "debug=smoke"])  # fmt: skip
    # no parent run (no sweep): a seed is done when its job dir says FINISHED with kpis.csv
    assert seedset.unfinished_seeds(dcfg, the_set, None) == []
    (the_set / "seed_1" / "eval" / "kpis.csv").unlink()
    assert seedset.unfinished_seeds(dcfg, the_set, None) == [1]
    assert run.set_job(dcfg, the_set, 0, None) == pytest.approx(
        float(_kpis(the_set / "seed_1")["all"]["mse"])
    )
    assert jobs.read_state(the_set)["running"] == [1]
    assert jobs.read_state(the_set)["members"] == ["seed_3", "seed_1"]


def test_a_crashed_set_fails_its_seeds(tmp_path, monkeypatch):
    dcfg = compose(["seeds=[0,1]", "controller=pid", "algo=none", *SMALL,
                    "tracking.enabled=false", "debug=smoke"])  # fmt: skip
    job = tmp_path / "crash"
    (job / ".hydra").mkdir(parents=True)

    def boom(members, trained):
        raise RuntimeError("evaluation exploded")

    monkeypatch.setattr(seedset, "evaluate_members", boom)
    assert math.isnan(run.set_job(dcfg, job, 5, None))
    assert jobs.read_state(job)["status"] == "FAILED"
    assert "evaluation exploded" in (job / "error.txt").read_text()
    for s in (0, 1):
        assert jobs.read_state(job / f"seed_{s}")["status"] == "FAILED"


@pytest.fixture(scope="module")
def ppo_set(tmp_path_factory):
    root = tmp_path_factory.mktemp("ppo_set")
    uri = fresh_store(root)
    common = ["controller=pid", "algo=ppo", *SMALL, f"tracking.uri={uri}", "debug=smoke"]
    return root, uri, _job(root, "set", [*common, "seeds=[0,2]"])


def test_a_trained_seed_evaluates_again_from_its_policy_pt(ppo_set):
    """Each seed's ``policy.pt`` and norm, evaluated anew, give its KPIs bit for bit."""
    from cps_bench.runner import reevaluate

    root, uri, the_set = ppo_set
    for s in (0, 2):
        member = the_set / f"seed_{s}"
        assert (member / "train" / "curves.csv").is_file()
        out = reevaluate.reevaluate(member, [], root / f"re{s}", say=lambda m: None)
        assert _differing(_kpis(member), _kpis(out)) <= MEASURED
        traj = (member / "eval" / "trajectories.csv").read_bytes()
        assert (out / "eval" / "trajectories.csv").read_bytes() == traj
    # two seeds trained apart: different policies
    assert _kpis(the_set / "seed_0")["all"]["mse"] != _kpis(the_set / "seed_2")["all"]["mse"]


def test_trained_set_runs_carry_policy_and_curves(ppo_set):
    from mlflow.tracking import MlflowClient

    root, uri, the_set = ppo_set
    client = MlflowClient(uri)
    for s in (0, 2):
        rid = jobs.read_state(the_set / f"seed_{s}")["run_id"]
        arts = {a.path for a in client.list_artifacts(rid)}
        assert {"eval", "plots", "policy.pt", "train"} <= arts
        metrics = client.get_run(rid).data.metrics
        assert "kpi/all/mse" in metrics and any(k.startswith("train/") for k in metrics)
        timing = json.loads((the_set / f"seed_{s}" / "timing.json").read_text())
        assert timing["train_cpu_s"] > 0 and timing["train_time_s"] > 0
