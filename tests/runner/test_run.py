"""The entry point end to end (``algo=none``), through the real CLI in a subprocess."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cps_bench.config import scenarios
from cps_bench.evaluation import kpi
from cps_bench.evaluation.evaluate import CSV_COLUMNS as KPI_COLUMNS
from cps_bench.runner.cli import expand, precheck, split_args
from tests.stores import fresh_store

REPO = Path(__file__).resolve().parents[2]
IN_DIST = ["none", "drift", "noise", "dos", "fdi"]
HELDOUT = list(scenarios.DEFAULT_HELDOUT)
SCENARIOS = IN_DIST + HELDOUT


def run_cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "CI": "true"}
    return subprocess.run(
        [sys.executable, "-m", "cps_bench.run", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def read_csv(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def pid_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("pid_run")
    uri = fresh_store(tmp)
    proc = run_cli(
        "controller=pid",
        "algo=none",
        "eval.episodes=2",
        "eval.timing_steps=10",  # the timing episode's length: not what these tests check
        f"tracking.uri={uri}",
        f"hydra.run.dir={tmp}/job",
        cwd=tmp,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return tmp, uri, proc


def test_writes_spec_files(pid_run):
    tmp, _, proc = pid_run
    job = tmp / "job"
    assert (job / ".hydra" / "config.yaml").is_file()
    traj = read_csv(job / "eval" / "trajectories.csv")
    cols = set(traj[0])
    assert {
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
    } <= cols
    assert {"k_a", "k_b"} <= cols  # each episode's own attack window
    assert len(traj) == len(SCENARIOS) * 2 * 300
    kpis = read_csv(job / "eval" / "kpis.csv")
    assert list(kpis[0]) == list(KPI_COLUMNS)
    assert [r["scenario"] for r in kpis] == [*IN_DIST, *HELDOUT, "all", "all_heldout"]
    assert "all" in proc.stdout and "mse" in proc.stdout  # the KPI table is printed
    assert sorted(p.name for p in (job / "plots").glob("*.png")) == [
        f"response_{s}.png" for s in sorted(SCENARIOS)
    ]


def _episodes(traj):
    out = {}
    for row in traj:
        out.setdefault((row["scenario"], int(row["episode"])), []).append(row)
    return out


def test_rows_satisfy_plant_recursion(pid_run):
    tmp, _, _ = pid_run
    traj = read_csv(tmp / "job" / "eval" / "trajectories.csv")
    worst = 0.0
    for rows in _episodes(traj).values():
        y = np.array([float(r["y"]) for r in rows])
        u = np.array([float(r["u"]) for r in rows])
        d = np.array([float(r["d"]) for r in rows])  # the load that acted with u
        tau = np.array([float(r["tau"]) for r in rows])
        assert np.all((u >= 0) & (u <= 10)) and np.abs(d).max() > 0
        pred = (1 - 0.1 / tau[:-1]) * y[:-1] + 0.1 * 1.5 / tau[:-1] * (u[:-1] + d[:-1])
        worst = max(worst, float(np.abs(pred - y[1:]).max()))
    assert worst < 1e-5  # float32 simulation, printed exactly


def test_kpis_equal_kpi_module_on_trajectories(pid_run):
    tmp, _, _ = pid_run
    traj = read_csv(tmp / "job" / "eval" / "trajectories.csv")
    kpis = {r["scenario"]: r for r in read_csv(tmp / "job" / "eval" / "kpis.csv")}
    eps = _episodes(traj)
    per_scenario = {}
    for sc in SCENARIOS:
        arr = {
            k: np.array([[float(r[k]) for r in eps[(sc, e)]] for e in range(2)])
            for k in ("r", "y", "u", "k_a", "k_b")
        }
        k_a, k_b = arr["k_a"][:, 0].astype(int), arr["k_b"][:, 0].astype(int)
        ref = kpi.episode_kpis(arr["r"], arr["y"], arr["u"], Ts=0.1, k_a=k_a, k_b=k_b)
        per_scenario[sc] = ref
        for key in kpi.KPI_KEYS:
            assert float(kpis[sc][key]) == pytest.approx(ref[key], rel=1e-6, abs=1e-9), (sc, key)
    for row, names in (("all", IN_DIST), ("all_heldout", HELDOUT)):
        for key in kpi.KPI_KEYS:
            mean = np.mean([per_scenario[sc][key] for sc in names])
            assert float(kpis[row][key]) == pytest.approx(mean, rel=1e-6, abs=1e-9), (row, key)
    assert float(kpis["all"]["train_time_s"]) == 0.0
    assert float(kpis["all"]["step_time_max_ms"]) > 0.0


def test_mlflow_run_finished_with_metrics_and_artifacts(pid_run):
    from mlflow.tracking import MlflowClient

    tmp, uri, _ = pid_run
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name("cps_bench")
    runs = client.search_runs([exp.experiment_id])
    assert len(runs) == 1
    run = runs[0]
    assert run.info.status == "FINISHED"
    assert run.info.run_name == "pid__none__lya__s0"
    assert "kpi/all/mse" in run.data.metrics and "kpi/dos/rei" in run.data.metrics
    assert run.data.params["controller.name"] == "pid"
    names = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert {"eval", "plots", "config"} <= names
    evals = {a.path for a in client.list_artifacts(run.info.run_id, "eval")}
    assert {"eval/kpis.csv", "eval/trajectories.csv"} <= evals


BAD_CLI = [
    (["plant.Ts=0"], "plant.Ts"),
    (["channel.p_drop=2"], "channel.p_drop"),
    (["controller=foo"], "controller=foo"),
    (["plant.Tss=1"], "plant.Tss"),
    (["attack.start=0.9"], "attack.start"),
]


@pytest.mark.slow  # command-line runs in subprocesses
def test_bad_config_one_line_no_traceback_no_run(tmp_path):
    uri = fresh_store(tmp_path)
    for overrides, key in BAD_CLI:
        proc = run_cli(
            *overrides, f"tracking.uri={uri}", f"hydra.run.dir={tmp_path}/job", cwd=tmp_path
        )
        assert proc.returncode == 2, (overrides, proc.stderr)
        lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("error: ") and key in lines[0], lines
        assert "Traceback" not in proc.stderr + proc.stdout
    assert not (tmp_path / "mlflow.db").exists()  # no store, so no RUNNING run
    assert not (tmp_path / "job").exists()


def test_precheck_messages():
    assert precheck(["controller=mpc"]) is None
    assert "one of adaptive, koopman, mpc, pid" in precheck(["controller=nope"])
    msg = precheck(["plant.Ts=abc"])
    assert msg.startswith("plant.Ts=abc is not allowed")
    assert precheck(["-m", "plant.Ts=0.1,-1"]).startswith("plant.Ts=-1")
    assert precheck(["--help"]) is None


def test_multirun_expansion():
    overrides, multirun, _ = split_args(
        ["-m", "algo=none", "reward=exp,lin", "seed=0,1", "hydra/launcher=basic"]
    )
    assert multirun and overrides == ["algo=none", "reward=exp,lin", "seed=0,1"]
    jobs = expand(overrides, multirun)
    assert len(jobs) == 4 and ["algo=none", "reward=lin", "seed=1"] in jobs


@pytest.mark.slow
def test_sigterm_marks_run_killed(tmp_path):
    """A job terminated from outside (a launcher's timeout) ends its run KILLED (MLflow's
    status for a run stopped from outside), not RUNNING, in one line, exit status 2."""
    import signal
    import time

    from mlflow.tracking import MlflowClient

    uri = fresh_store(tmp_path)
    env = {**os.environ, "CI": "true"}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cps_bench.run",
            "controller=koopman",
            "algo=none",
            "eval.episodes=64",
            f"tracking.uri={uri}",
            f"hydra.run.dir={tmp_path}/job",
        ],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    for line in proc.stdout:  # wait until the run exists and the evaluation is under way
        if "evaluating" in line:
            break
    time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 2, out[-2000:]
    errors = [ln for ln in out.splitlines() if ln.startswith("error: ")]
    assert len(errors) == 1 and errors[0].startswith("error: interrupted by SIGTERM: ")
    assert "Traceback" not in out
    client = MlflowClient(uri)
    runs = client.search_runs([client.get_experiment_by_name("cps_bench").experiment_id])
    assert [r.info.status for r in runs] == ["KILLED"]
