"""Multirun sweeps through the real CLI: parent run, crashed jobs, resume, launchers, remote store.

All slow (subprocess sweeps): ``make test-slow`` runs them.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.stores import fresh_store

REPO = Path(__file__).resolve().parents[2]


CRASH_JOB_1 = (
    "+hydra.callbacks.crash._target_=tests.hooks.CrashJob",
    "+hydra.callbacks.crash.job=1",
)


def sweep(*args: str, cwd: Path, env_extra: dict | None = None, timeout: int = 600):
    env = {**os.environ, "CI": "true", "PYTHONPATH": str(REPO), **(env_extra or {})}
    return subprocess.run(
        [sys.executable, "-m", "cps_bench.run", "-m", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def runs_by_status(uri: str, experiment: str = "cps_bench"):
    from mlflow.tracking import MlflowClient

    client = MlflowClient(uri)
    exp = client.get_experiment_by_name(experiment)
    runs = client.search_runs([exp.experiment_id])
    parents = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    children = [r for r in runs if "mlflow.parentRunId" in r.data.tags]
    return client, parents, children


@pytest.mark.slow
@pytest.mark.ci
def test_crashed_job_fails_alone_then_resume_reruns_only_it(tmp_path):
    """A crashed job fails alone; ``sweep.resume=true`` reruns it alone, under the same parent."""
    uri = fresh_store(tmp_path)
    args = ("controller=pid,mpc,adaptive", "algo=none", "eval.episodes=1", f"tracking.uri={uri}")
    proc = sweep(*args, *CRASH_JOB_1, cwd=tmp_path)
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert "job 1" in proc.stderr and "forced crash of job 1" in proc.stderr
    # progress: one line per change under CI=true, with counts, ETA and the best job
    progress = [ln for ln in proc.stdout.splitlines() if ln.startswith("[cps_bench] sweep ")]
    assert any("ETA 0:0" in ln for ln in progress), progress
    assert "3/3 jobs (2 done, 1 failed, 0 running)" in progress[-2], progress
    assert "best all.mse=" in progress[-2]
    assert "2/3 jobs finished; failed: 1_mpc_none_lya_s0" in progress[-1]
    client, parents, children = runs_by_status(uri)
    assert len(parents) == 1 and parents[0].info.status == "FAILED"
    assert parents[0].info.run_name.startswith("cps_bench sweep ")
    assert parents[0].info.run_name.endswith(" (3 jobs)")
    assert (
        parents[0].data.metrics["sweep/done"] == 2 and parents[0].data.metrics["sweep/failed"] == 1
    )
    status = {r.info.run_name: r.info.status for r in children}
    assert status == {
        "pid__none__lya__s0": "FINISHED",
        "mpc__none__lya__s0": "FAILED",
        "adaptive__none__lya__s0": "FINISHED",
    }
    assert all(r.data.tags["mlflow.parentRunId"] == parents[0].info.run_id for r in children)
    assert all(r.data.tags["pid"].isdigit() and r.data.tags["host"] for r in children)
    pid_run = next(r for r in children if r.info.run_name == "pid__none__lya__s0")
    assert pid_run.data.tags["mlflow.note.content"].startswith("all: mse=")
    (sweep_dir,) = (tmp_path / "multirun").glob("*/*")
    job1 = next(sweep_dir.glob("1_*"))
    assert (job1 / "error.txt").is_file() and not (job1 / "eval" / "kpis.csv").exists()
    text = (sweep_dir / "report" / "kpis.csv").read_text()
    assert "pid" in text and "adaptive" in text and "mpc,none" not in text

    proc = sweep(*args, "sweep.resume=true", cwd=tmp_path)  # no sweep dir given: found
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert f"resuming the sweep in multirun/{sweep_dir.parent.name}/{sweep_dir.name}" in proc.stdout
    assert proc.stdout.count("already FINISHED: skipped") == 2
    assert "3/3 jobs finished" in proc.stdout
    client, parents, children = runs_by_status(uri)
    assert len(parents) == 1 and parents[0].info.status == "FINISHED"
    finished = sorted(r.info.run_name for r in children if r.info.status == "FINISHED")
    assert finished == ["adaptive__none__lya__s0", "mpc__none__lya__s0", "pid__none__lya__s0"]
    assert len(children) == 4  # the failed attempt stays, FAILED
    assert all(r.data.tags["mlflow.parentRunId"] == parents[0].info.run_id for r in children)
    assert not (job1 / "error.txt").exists()
    assert "mpc,none" in (sweep_dir / "report" / "kpis.csv").read_text()


@pytest.mark.slow
def test_joblib_two_jobs_in_parallel(tmp_path):
    uri = fresh_store(tmp_path)
    proc = sweep(
        "controller=pid,mpc",
        "algo=none",
        "eval.episodes=1",
        "hydra/launcher=joblib",
        "hydra.launcher.n_jobs=2",
        f"tracking.uri={uri}",
        f"hydra.sweep.dir={tmp_path}/sweep",
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    _, parents, children = runs_by_status(uri)
    assert [p.info.status for p in parents] == ["FINISHED"]
    assert sorted(r.info.status for r in children) == ["FINISHED", "FINISHED"]
    pids = {r.data.tags.get("pid") for r in children}
    assert len(pids) == 2  # two worker processes


@pytest.mark.slow
def test_submitit_local_two_jobs(tmp_path):
    uri = fresh_store(tmp_path)
    proc = sweep(
        "controller=pid,mpc",
        "algo=none",
        "eval.episodes=1",
        "hydra/launcher=submitit_local",
        "hydra.launcher.timeout_min=10",
        f"tracking.uri={uri}",
        f"hydra.sweep.dir={tmp_path}/sweep",
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    _, parents, children = runs_by_status(uri)
    assert [p.info.status for p in parents] == ["FINISHED"]
    assert sorted(r.info.status for r in children) == ["FINISHED", "FINISHED"]
    assert all(r.data.tags["mlflow.parentRunId"] == parents[0].info.run_id for r in children)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_sweep_against_mlflow_server(tmp_path):
    port = _free_port()
    server = subprocess.Popen(
        [
            str(Path(sys.executable).parent / "mlflow"),
            "server",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--backend-store-uri",
            f"sqlite:///{tmp_path}/server.db",
            "--default-artifact-root",
            str(tmp_path / "server_artifacts"),
            "--workers",
            "1",
        ],
        cwd=tmp_path,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # its own process group: stop it and its workers together
    )
    uri = f"http://127.0.0.1:{port}"
    try:
        import urllib.request

        deadline = time.time() + 90
        while True:
            try:
                urllib.request.urlopen(f"{uri}/health", timeout=2)
                break
            except OSError:
                if time.time() > deadline or server.poll() is not None:
                    pytest.fail("mlflow server did not start")
                time.sleep(0.5)
        proc = sweep(
            "controller=pid,mpc",
            "algo=none",
            "eval.episodes=1",
            f"tracking.uri={uri}",
            f"hydra.sweep.dir={tmp_path}/sweep",
            cwd=tmp_path,
        )
        assert proc.returncode == 0, proc.stderr[-3000:]
        _, parents, children = runs_by_status(uri)
        assert [p.info.status for p in parents] == ["FINISHED"]
        assert sorted(r.info.status for r in children) == ["FINISHED", "FINISHED"]
        assert all("kpi/all/mse" in r.data.metrics for r in children)
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)


@pytest.mark.slow
def test_smoke_card_sweep(tmp_path):
    """The card's command at the smoke budget: 8 trained jobs under one parent, the report."""
    uri = fresh_store(tmp_path)
    proc = sweep(
        "algo=ppo,ddpg",
        "reward=exp,pro,lya,lin",
        "debug=smoke",
        "hydra/launcher=joblib",
        "hydra.launcher.n_jobs=2",
        f"tracking.uri={uri}",
        f"hydra.sweep.dir={tmp_path}/sweep",
        cwd=tmp_path,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    client, parents, children = runs_by_status(uri)
    assert len(parents) == 1 and parents[0].info.status == "FINISHED"
    assert len(children) == 8
    for run in children:
        assert run.info.status == "FINISHED"
        assert run.data.tags["mlflow.parentRunId"] == parents[0].info.run_id
        assert "kpi/all/mse" in run.data.metrics
        assert any(k.startswith("train/") for k in run.data.metrics)
        arts = {a.path for a in client.list_artifacts(run.info.run_id)}
        assert {"eval", "plots", "config", "policy.pt"} <= arts
    report = tmp_path / "sweep" / "report"
    for name in (
        "radar_pid_ppo.png",
        "radar_pid_ddpg.png",
        "dynamic_response.png",
        "kpis.csv",
        "kpis.md",
    ):
        assert (report / name).is_file(), name
    from cps_bench.report.build import build_report

    result = build_report(tmp_path / "sweep", tmp_path / "report_again")
    assert {k: v.n_polygons for k, v in result.radars.items()} == {"pid_ppo": 4, "pid_ddpg": 4}
    parent_arts = {a.path for a in client.list_artifacts(parents[0].info.run_id, "report")}
    assert "report/kpis.md" in parent_arts


@pytest.mark.slow
@pytest.mark.ci
def test_seed_set_sweep(tmp_path):
    """Two seed-set jobs (``seeds=[0,1]``): four runs under one parent, the report per seed."""
    import csv

    uri = fresh_store(tmp_path)
    proc = sweep(
        "controller=pid",
        "algo=none,ppo",
        "seeds=[0,1]",
        "debug=smoke",
        "eval.scenarios=[none,fdi]",
        "eval.heldout=[fdi_act]",
        "hydra/launcher=joblib",
        "hydra.launcher.n_jobs=2",
        f"tracking.uri={uri}",
        f"hydra.sweep.dir={tmp_path}/sweep",
        cwd=tmp_path,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "sweep done" in proc.stdout and "4/4 jobs finished" in proc.stdout
    client, parents, children = runs_by_status(uri)
    assert len(parents) == 1 and parents[0].info.status == "FINISHED"
    assert sorted(r.info.run_name for r in children) == [
        "pid__none__lya__s0", "pid__none__lya__s1", "pid__ppo__lya__s0", "pid__ppo__lya__s1"
    ]  # fmt: skip
    for run in children:
        assert run.info.status == "FINISHED" and "kpi/all/mse" in run.data.metrics
        assert run.data.tags["job_dir"].endswith(f"seed_{run.data.tags['seed']}")
    sets = sorted((tmp_path / "sweep").glob("*_s0-1"))
    assert [p.name for p in sets] == ["0_pid_none_lya_s0-1", "1_pid_ppo_lya_s0-1"]
    assert (sets[1] / "seed_1" / "policy.pt").is_file()
    with (tmp_path / "sweep" / "report" / "kpis.csv").open() as f:
        rows = [r for r in csv.DictReader(f) if r["scenario"] == "all"]
    assert sorted(r["n_seeds"] for r in rows) == ["2", "2"], rows
