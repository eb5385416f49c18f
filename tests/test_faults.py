"""Faults end in one line and lose nothing: bad stores, bad keys, a killed job, a server outage."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.test_sweep import REPO, runs_by_status

ENV = {"CI": "true", "PYTHONPATH": str(REPO)}


def cli(*args: str, cwd: Path, timeout: int = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "cps_bench.run", *args],
        cwd=cwd,
        env={**os.environ, **ENV},
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def one_error_line(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert "Traceback" not in proc.stdout + proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    return lines[0]


def test_bad_tracking_stores_named_in_one_line(tmp_path):
    from cps_bench.cli import prepare

    (tmp_path / "afile").write_text("not a folder")
    cases = [
        ("ftp://nowhere/x", "the scheme must be sqlite:///<file>, http(s)://<host>:<port> or"),
        (f"sqlite:///{tmp_path}/afile/mlflow.db", f"{tmp_path}/afile is not a folder"),
        ("http://127.0.0.1:9/", "no MLflow server answers at http://127.0.0.1:9/ within 3 s"),
    ]
    for uri, why in cases:
        t0 = time.perf_counter()
        _, err = prepare(["algo=none", f"tracking.uri={uri}"])
        assert err.startswith(f"tracking.uri={uri} is not allowed: {why}"), err
        assert time.perf_counter() - t0 < 15  # not MLflow's minutes of retries
    _, err = prepare(["-m", "controller=pid,mpc", "tracking.uri=ftp://x/y"])
    assert err.startswith("tracking.uri=ftp://x/y is not allowed: the scheme must be")
    assert prepare(["algo=none", "tracking.enabled=false", "tracking.uri=ftp://x/y"])[1] is None


def test_unknown_keys_and_launchers_named_in_one_line():
    from cps_bench.cli import prepare

    err = prepare(["+unknown_key=1"])[1]
    assert err.startswith("unknown_key=1 is not allowed: not a configuration key"), err
    assert "algo" in err and "tracking" in err  # names what is allowed
    err = prepare(["+plant.Tss=1"])[1]
    assert err.startswith("plant.Tss=1 is not allowed: not a configuration key"), err
    err = prepare(["-m", "hydra/launcher=nonexistent", "algo=none"])[1]
    assert err.startswith("hydra/launcher=nonexistent is not an option: one of "), err
    assert "joblib" in err and "slurm" in err and "submitit_local" in err, err
    err = prepare(["-m", "sweep.resume=maybe"])[1]
    assert err == "sweep.resume=maybe is not allowed: sweep.resume is true or false"
    assert prepare(["sweep.resume=true"])[1].startswith("sweep.resume=true is not allowed")


@pytest.mark.slow  # command-line runs in subprocesses
def test_bad_input_exits_2_with_one_line_and_no_run(tmp_path):
    for args, start in [
        (["tracking.uri=ftp://nowhere/x"], "error: tracking.uri=ftp://nowhere/x is not allowed"),
        (["-m", "hydra/launcher=nonexistent"], "error: hydra/launcher=nonexistent is not an"),
    ]:
        line = one_error_line(cli(*args, f"hydra.run.dir={tmp_path}/job", cwd=tmp_path))
        assert line.startswith(start), line
    assert not (tmp_path / "job").exists() and not (tmp_path / "multirun").exists()
    assert not list(tmp_path.rglob("*.db"))  # no store: no RUNNING run anywhere


def _wait_for(pred, timeout: float, what: str, proc=None):
    deadline = time.time() + timeout
    while time.time() < deadline:
        value = pred()
        if value:
            return value
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"the sweep ended before {what}: {proc.stdout.read()[-3000:]}")
        time.sleep(0.2)
    pytest.fail(f"timed out waiting for {what}")


def _job_state(sweep_dir: Path, prefix: str) -> dict | None:
    for path in sweep_dir.glob(f"{prefix}_*/job.json"):
        try:
            return json.loads(path.read_text())
        except ValueError:
            return None
    return None


@pytest.mark.slow
def test_sigkill_mid_training_ends_run_killed(tmp_path):
    """A job killed by SIGKILL while it trains: after the sweep its run is KILLED, not RUNNING."""
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    sweep_dir = tmp_path / "sweep"
    proc = subprocess.Popen(
        [sys.executable, "-m", "cps_bench.run", "-m", "algo=ppo", "controller=pid,mpc",
         "debug=smoke", "train.total_frames=20000", "hydra/launcher=joblib",
         "hydra.launcher.n_jobs=2", f"tracking.uri={uri}", f"hydra.sweep.dir={sweep_dir}"],
        cwd=tmp_path, env={**os.environ, **ENV}, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        state = _wait_for(
            lambda: (s := _job_state(sweep_dir, "0")) and s.get("run_id") and s,
            300, "job 0 to start", proc,
        )  # fmt: skip
        _wait_for(lambda: list(sweep_dir.glob("0_*/train/*")), 300, "training output", proc)
        os.kill(int(state["pid"]), signal.SIGKILL)
        out, _ = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode != 0, out[-3000:]
    assert "ended run pid__ppo__lya__s0 as KILLED" in out, out[-3000:]
    client, parents, children = runs_by_status(uri)
    assert [p.info.status for p in parents] == ["FAILED"]
    status = {r.info.run_name: r.info.status for r in children}
    assert status["pid__ppo__lya__s0"] == "KILLED", status
    assert "RUNNING" not in status.values(), status
    killed = next(r for r in children if r.info.run_name == "pid__ppo__lya__s0")
    assert f"pid {state['pid']}" in killed.data.tags["cps_bench.killed_reason"]


def _mlflow_server(tmp_path: Path, port: int) -> subprocess.Popen:
    server = subprocess.Popen(
        [str(Path(sys.executable).parent / "mlflow"), "server", "--host", "127.0.0.1",
         "--port", str(port), "--backend-store-uri", f"sqlite:///{tmp_path}/server.db",
         "--default-artifact-root", str(tmp_path / "server_artifacts"), "--workers", "1"],
        cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        start_new_session=True,  # its own process group: stop it and its workers together
    )  # fmt: skip
    from cps_bench.tracking import check_uri

    _wait_for(lambda: check_uri(f"http://127.0.0.1:{port}") is None, 120, "mlflow server")
    return server


def _stop(server: subprocess.Popen) -> None:
    """Stop the server and its workers (its process group), if still there."""
    try:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=20)
    except ProcessLookupError:
        return
    except subprocess.TimeoutExpired:
        os.killpg(server.pid, signal.SIGKILL)
        server.wait(timeout=20)


@pytest.mark.slow
def test_server_outage_during_sweep_then_sync(tmp_path):
    """The server stops during a two-job sweep: jobs finish, files stay; sync logs them once."""
    from tests.test_sweep import _free_port

    port = _free_port()
    uri = f"http://127.0.0.1:{port}"
    sweep_dir = tmp_path / "sweep"
    server = _mlflow_server(tmp_path, port)
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", "cps_bench.run", "-m", "controller=pid,mpc", "algo=none",
             "eval.episodes=4", f"tracking.uri={uri}", f"hydra.sweep.dir={sweep_dir}"],
            cwd=tmp_path, env={**os.environ, **ENV}, stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        _wait_for(lambda: (s := _job_state(sweep_dir, "0")) and s.get("run_id"), 300, "job 0", proc)
        _stop(server)
        out, _ = proc.communicate(timeout=600)
        assert proc.returncode == 1, out[-3000:]
        assert "Traceback" not in out, out[-3000:]
        assert "not logged:" in out and "python -m cps_bench.sync" in out, out[-3000:]
        for prefix in ("0", "1"):
            state = _job_state(sweep_dir, prefix)
            assert state["status"] == "FINISHED" and state["not_logged"], state
            assert next(sweep_dir.glob(f"{prefix}_*/eval/kpis.csv")).is_file()
        server = _mlflow_server(tmp_path, port)
        for attempt in range(2):  # idempotent
            sync = subprocess.run(
                [sys.executable, "-m", "cps_bench.sync", str(sweep_dir)],
                cwd=tmp_path, env={**os.environ, **ENV}, capture_output=True, text=True,
                timeout=300,
            )  # fmt: skip
            assert sync.returncode == 0, sync.stderr[-3000:]
            expected = "2 jobs synced, 0 already" if attempt == 0 else "0 jobs synced, 2 already"
            assert expected in sync.stdout, sync.stdout
            client, parents, children = runs_by_status(uri)
            assert [p.info.status for p in parents] == ["FINISHED"]
            names = sorted(r.info.run_name for r in children)
            assert names == ["mpc__none__lya__s0", "pid__none__lya__s0"], names
            for run in children:
                assert run.info.status == "FINISHED"
                assert run.data.tags["mlflow.parentRunId"] == parents[0].info.run_id
                assert len(client.get_metric_history(run.info.run_id, "kpi/all/mse")) == 1
                assert run.data.tags["mlflow.note.content"].startswith("all: mse=")
                arts = {a.path for a in client.list_artifacts(run.info.run_id, "eval")}
                assert "eval/kpis.csv" in arts
    finally:
        _stop(server)
