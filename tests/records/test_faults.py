"""Faults end in one line and lose nothing: bad stores, bad keys, a killed job, a server outage.

One test (at least) per fault of docs/faults.md: an unwritable or too small output folder, a
full disk mid-run, an unreadable policy.pt, unreadable checkpoints, SIGINT / SIGTERM of a run
and of a sweep, SIGKILL then ``train.resume``, two processes on a fresh store, a report over
a job whose files are unreadable. Each asserts the one line, the exit status, the files kept
and the MLflow state.
"""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tests.runner.test_sweep import REPO, runs_by_status
from tests.stores import fresh_store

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
    from cps_bench.runner.cli import prepare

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
    from cps_bench.runner.cli import prepare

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
    uri = fresh_store(tmp_path)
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
    from cps_bench.records.tracking import check_uri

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
    from tests.runner.test_sweep import _free_port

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
        assert "not logged:" in out and "cps-bench sync" in out, out[-3000:]
        for prefix in ("0", "1"):
            state = _job_state(sweep_dir, prefix)
            assert state["status"] == "FINISHED" and state["not_logged"], state
            assert next(sweep_dir.glob(f"{prefix}_*/eval/kpis.csv")).is_file()
        server = _mlflow_server(tmp_path, port)
        for attempt in range(2):  # idempotent
            sync = subprocess.run(
                [sys.executable, "-m", "cps_bench.runner.sync", str(sweep_dir)],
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


# --------------------------------------------------------------------------- helpers

SMALL = ["algo=none", "eval.episodes=1", "eval.scenarios=[none]", "eval.heldout=[]",
         "eval.timing_steps=10"]  # fmt: skip


def error_lines(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.strip()]


def the_line(err: str) -> str:
    """The one line of a fault on stderr (nothing else there, no traceback)."""
    lines = error_lines(err)
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    assert "Traceback" not in err
    return lines[0]


def all_runs(uri: str) -> list:
    from mlflow.tracking import MlflowClient

    client = MlflowClient(uri)
    return [r for e in client.search_experiments() for r in client.search_runs([e.experiment_id])]


def dead_process() -> dict[str, str]:
    """``host``, ``pid``, ``pid_started`` of a process that has ended."""
    import socket

    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    import psutil

    started = f"{psutil.Process(proc.pid).create_time():.3f}"
    proc.wait()
    return {"host": socket.gethostname(), "pid": str(proc.pid), "pid_started": started}


# --------------------------------------------------------------------------- storage


def test_unwritable_output_folder_is_one_line_naming_the_key(tmp_path):
    """``hydra.run.dir`` / ``hydra.sweep.dir`` that cannot be created or written: one line
    naming the key before Hydra starts; a good folder is probed and left as it was."""
    from cps_bench.runner.cli import prepare

    (tmp_path / "afile").write_text("a file, not a folder")
    _, err = prepare(["algo=none", "hydra.run.dir=/proc/forbidden"])
    assert err == (
        "hydra.run.dir=/proc/forbidden is not allowed: /proc/forbidden cannot be written "
        "(No such file or directory)"
    )
    _, err = prepare(["-m", "algo=none", f"hydra.sweep.dir={tmp_path}/afile/sweep"])
    assert (
        err
        == f"hydra.sweep.dir={tmp_path}/afile/sweep is not allowed: {tmp_path}/afile is not a folder"
    )
    deep = tmp_path / "new" / "deeper"
    assert prepare(["algo=none", f"hydra.run.dir={deep}"])[1] is None
    assert not (tmp_path / "new").exists()  # the probe leaves no folder (Hydra creates it)
    interpolated = f"hydra.run.dir={tmp_path}/runs/${{now:%H-%M-%S}}"
    assert prepare(["algo=none", interpolated])[1] is None
    assert not (tmp_path / "runs").exists()


def test_outputs_larger_than_the_free_space_stop_before_work(tmp_path, monkeypatch, capsys):
    """The free-space estimate (trajectories grow with episodes x scenarios x steps): more than
    the free space stops the command, more than half of it warns."""
    from cps_bench.config.schema import load
    from cps_bench.records import storage
    from cps_bench.runner.cli import prepare

    need = storage.job_bytes(load(["algo=none", "eval.episodes=16"]))
    assert need > storage.job_bytes(load(["algo=none", "eval.episodes=2"]))
    assert storage.job_bytes(load(["algo=ddpg"])) > need  # the replay buffer in checkpoints
    args = ["algo=none", "eval.episodes=16", f"hydra.run.dir={tmp_path}/job"]
    monkeypatch.setattr(storage, "free_bytes", lambda folder: need // 2)
    _, err = prepare(args)
    assert err.startswith(f"hydra.run.dir={tmp_path}/job is not allowed: the outputs need about ")
    assert err.endswith(" free on its disk (fewer eval.episodes or scenarios, or another folder)")
    _, err = prepare(
        ["-m", "algo=none", "seed=0,1", "eval.episodes=8", f"hydra.sweep.dir={tmp_path}/s"]
    )
    assert err.startswith(f"hydra.sweep.dir={tmp_path}/s is not allowed: the outputs need about")
    monkeypatch.setattr(storage, "free_bytes", lambda folder: int(need * 1.5))
    assert prepare(args)[1] is None
    warning = capsys.readouterr().err
    assert warning.startswith(f"warning: hydra.run.dir={tmp_path}/job: the outputs need about ")


class FullDisk:
    """Writes of ``eval/trajectories.csv`` fail with ENOSPC after ``after`` bytes: a disk
    that fills up while the job writes its largest file (every other file is written)."""

    def __init__(self, monkeypatch, name: str = "trajectories.csv", after: int = 4096):
        real_open = Path.open

        def open_(path, mode="r", *args, **kwargs):
            f = real_open(path, mode, *args, **kwargs)
            if "w" in mode and Path(path).name.startswith(f".{name}."):
                return _Filling(f, after)
            return f

        monkeypatch.setattr(Path, "open", open_)


class _Filling:
    def __init__(self, f, after: int):
        self._f, self._left = f, after

    def write(self, data):
        self._left -= len(data)
        if self._left < 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return self._f.write(data)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._f.close()

    def __getattr__(self, name):
        return getattr(self._f, name)


def test_full_disk_mid_run_keeps_the_kpis_in_one_line(tmp_path, monkeypatch, capsys):
    """A disk that fills up while trajectories.csv is written: one line (what stopped, what
    was kept, where), exit 2; eval/kpis.csv kept, no file cut mid-row, no temporary file;
    job.json FAILED; the MLflow run FAILED with every KPI and kpis.csv."""
    from cps_bench import run
    from cps_bench.config.schema import compose

    uri = fresh_store(tmp_path)
    job = tmp_path / "job"
    dcfg = compose([*SMALL, f"tracking.uri={uri}"])
    FullDisk(monkeypatch)
    with pytest.raises(SystemExit) as ended:
        run.single_job(dcfg, job)
    assert ended.value.code == 2
    line = the_line(capsys.readouterr().err)
    state = json.loads((job / "job.json").read_text())
    rid = state["run_id"]
    assert line == (
        "error: no space left on device writing eval/trajectories.csv: pid__none__lya__s0 "
        f"stopped, marked FAILED; its KPIs are in MLflow run {rid}; kept in {job}: eval/kpis.csv"
    )
    assert state["status"] == "FAILED" and state["fault"] == "storage"
    assert (job / "eval" / "kpis.csv").read_text().startswith("scenario,mse,")
    assert sorted(p.name for p in (job / "eval").iterdir()) == ["kpis.csv"]  # nothing cut
    assert not list(job.rglob("*.tmp"))
    (r,) = all_runs(uri)
    assert r.info.status == "FAILED" and r.info.run_id == rid
    assert r.data.metrics["kpi/all/mse"] > 0 and len(r.data.metrics) > 20
    from mlflow.tracking import MlflowClient

    arts = [a.path for a in MlflowClient(uri).list_artifacts(rid, "eval")]
    assert arts == ["eval/kpis.csv"]


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    """Atomic writes: a write that fails keeps the file as it was and removes its temporary
    (the space it took is free again); a full disk's error names the file."""
    from cps_bench.records import atomic

    path = tmp_path / "kpis.csv"
    atomic.write_text(path, "old\n")
    with pytest.raises(atomic.WriteError) as err, atomic.open_atomic(path) as f:
        f.write("new, half a row")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    assert err.value.errno == errno.ENOSPC and err.value.filename == str(path)
    assert path.read_text() == "old\n" and sorted(p.name for p in tmp_path.iterdir()) == [
        "kpis.csv"
    ]
    with pytest.raises(ValueError), atomic.open_atomic(path) as f:  # not a storage error: as is
        f.write("x")
        raise ValueError("bug")
    assert path.read_text() == "old\n" and len(list(tmp_path.iterdir())) == 1


@pytest.mark.slow  # a real full disk: a tmpfs mounted for the test (root only)
def test_full_disk_on_a_tmpfs_through_the_cli(tmp_path):
    mnt = tmp_path / "small"
    mnt.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=12m", "tmpfs", str(mnt)],
                             capture_output=True, text=True)  # fmt: skip
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.strip()}")
    try:
        uri = fresh_store(tmp_path)
        job = mnt / "job"
        proc = cli("algo=none", "debug=smoke", f"hydra.run.dir={job}", f"tracking.uri={uri}",
                   "+hydra.callbacks.fill._target_=tests.hooks.FillDisk", cwd=tmp_path,
                   timeout=300)  # fmt: skip
        assert proc.returncode == 2, proc.stderr[-2000:]
        line = the_line(proc.stderr)
        assert line.startswith("error: no space left on device writing eval/trajectories.csv: ")
        assert line.endswith(f"; kept in {job}: eval/kpis.csv"), line
        assert sorted(p.name for p in (job / "eval").iterdir()) == ["kpis.csv"]
        assert json.loads((job / "job.json").read_text())["status"] == "FAILED"
        (r,) = all_runs(uri)
        assert r.info.status == "FAILED" and "kpi/all/mse" in r.data.metrics
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


# --------------------------------------------------------------------------- unreadable files

BROKEN = {
    "random bytes": b"not a torch file at all",
    "zeros": b"\0" * 64,
    "empty": b"",
    "cut short": None,  # the first half of a real policy.pt
}


@pytest.mark.parametrize("kind", list(BROKEN))
def test_unreadable_policy_is_one_line_without_weights_only(tmp_path, capsys, kind):
    """``cps_bench.evaluation.evaluate`` of a job whose policy.pt is damaged: one line naming the file,
    exit 2, no run created; never torch's advice to load with ``weights_only=False``."""
    import torch
    from omegaconf import OmegaConf

    from cps_bench.config.schema import compose
    from cps_bench.runner import reevaluate

    job = tmp_path / "job"
    (job / ".hydra").mkdir(parents=True)
    dcfg = compose(["algo=ppo", f"tracking.uri=sqlite:///{tmp_path}/mlflow.db"])
    (job / ".hydra" / "config.yaml").write_text(OmegaConf.to_yaml(dcfg))
    (job / ".hydra" / "overrides.yaml").write_text("- algo=ppo\n")
    data = BROKEN[kind]
    if data is None:
        torch.save({"format": 1, "actor": {"w": torch.zeros(64, 64)}}, job / "policy.pt")
        data = (job / "policy.pt").read_bytes()[:300]
    (job / "policy.pt").write_bytes(data)
    with pytest.raises(SystemExit) as ended:
        reevaluate.cli([str(job), "--out", str(tmp_path / "out")])
    assert ended.value.code == 2
    line = the_line(capsys.readouterr().err)
    assert line.startswith(
        f"error: job_dir={job} is not allowed: {job / 'policy.pt'} cannot be read ("
    )
    assert line.endswith("; retrain the job or copy its policy.pt again"), line
    assert "weights_only" not in line and "can still be loaded" not in line
    assert not (tmp_path / "mlflow.db").exists()


def test_unreadable_checkpoints_stop_before_any_run(tmp_path, capsys):
    """``train.resume=true`` with both checkpoints unreadable: one line before a run or a
    RUNNING state is written; the state a killed process left RUNNING is ended KILLED."""
    from cps_bench import run
    from cps_bench.config.schema import compose
    from cps_bench.records import jobs, tracking

    uri = fresh_store(tmp_path)
    job = tmp_path / "job"
    job.mkdir()
    (job / "checkpoint.pt").write_bytes(b"\0" * 64)
    (job / "checkpoint.prev.pt").write_bytes(b"cut")
    old = tracking.start_parent(uri, "cps_bench", "pid__ppo__lya__s0")  # the killed run
    jobs.write_state(job, status="RUNNING", run_id=old, **dead_process())
    dcfg = compose(["algo=ppo", "debug=smoke", "train.resume=true", f"tracking.uri={uri}"])
    with pytest.raises(SystemExit) as ended:
        run.single_job(dcfg, job)
    assert ended.value.code == 2
    out, err = capsys.readouterr()
    assert the_line(err).startswith(
        f"error: train.resume=True is not allowed: {job / 'checkpoint.prev.pt'} cannot be read ("
    )
    assert f"ended the job left RUNNING in {job} and MLflow run {old} as KILLED" in out
    assert [r.info.status for r in all_runs(uri)] == ["KILLED"]  # no new run
    assert jobs.read_state(job)["status"] == "KILLED"


# --------------------------------------------------------------------------- orphans, resume


def test_a_dead_process_running_job_is_ended_killed_and_continued(tmp_path):
    """A job dir found RUNNING by a process that is gone: its run ended KILLED (reason tag),
    the state KILLED, the run offered for ``train.resume``; a live process's is refused."""
    from cps_bench.records import jobs, tracking
    from cps_bench.records.faults import Fault

    uri = fresh_store(tmp_path)
    job = tmp_path / "job"
    rid = tracking.start_parent(uri, "cps_bench", "pid__ppo__lya__s0")
    dead = dead_process()
    jobs.write_state(job, status="RUNNING", run_id=rid, **dead)
    said = []
    assert jobs.take_over(job, uri, "hydra.run.dir=x", said.append) == rid
    assert said == [
        f"[cps_bench] ended the job left RUNNING in {job} and MLflow run {rid} as KILLED: "
        f"its process (host {dead['host']}, pid {dead['pid']}) is gone: killed (SIGKILL, out "
        "of memory)"
    ]
    (r,) = all_runs(uri)
    assert r.info.status == "KILLED" and "is gone" in r.data.tags[tracking.KILLED_REASON_TAG]
    assert jobs.read_state(job)["status"] == "KILLED"
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        import psutil

        started = f"{psutil.Process(live.pid).create_time():.3f}"
        jobs.write_state(job, status="RUNNING", pid=str(live.pid), pid_started=started)
        with pytest.raises(Fault, match=f"hydra.run.dir=x is not allowed: {job} is in use by"):
            jobs.take_over(job, uri, "hydra.run.dir=x", said.append)
    finally:
        live.kill()
        live.wait()


def test_resume_continues_the_same_run_and_its_metric_history(tmp_path):
    """``Tracker(resume_run_id=...)``: the same run, RUNNING again, params kept, metric
    history continued, then FINISHED."""
    from mlflow.tracking import MlflowClient

    from cps_bench.records import tracking

    uri = fresh_store(tmp_path)
    with pytest.raises(KeyboardInterrupt), tracking.Tracker(uri, "e", "job",
                                                             params={"train": {"resume": False}}) as tr:  # fmt: skip
        tr.log_metric_series({"train/mse": [(100, 1.0), (200, 0.5)]})
        raise KeyboardInterrupt
    client = MlflowClient(uri)
    assert client.get_run(tr.run_id).info.status == "KILLED"
    with tracking.Tracker(uri, "e", "job", params={"train": {"resume": True}},
                          resume_run_id=tr.run_id) as again:  # fmt: skip
        assert again.resumed and again.run_id == tr.run_id
        assert client.get_run(tr.run_id).info.status == "RUNNING"
        again.log_metric_series({"train/mse": [(300, 0.25)]})
    run = client.get_run(tr.run_id)
    assert run.info.status == "FINISHED" and run.data.params["train.resume"] == "False"
    assert tracking.KILLED_REASON_TAG not in run.data.tags
    steps = [m.step for m in client.get_metric_history(tr.run_id, "train/mse")]
    assert steps == [100, 200, 300]
    assert len(client.search_runs([client.get_experiment_by_name("e").experiment_id])) == 1


@pytest.mark.slow
@pytest.mark.ci
def test_sigkill_then_resume_continues_the_same_run(tmp_path):
    """SIGKILL of a single training run, then ``train.resume=true``: the killed run is ended
    and continued (one MLflow run, its metric history going on, FINISHED), the resume says
    its frame, training times add the segment before the kill."""
    import torch

    uri = fresh_store(tmp_path)
    job = tmp_path / "job"
    args = ["algo=ppo", "debug=smoke", "train.total_frames=24000", f"hydra.run.dir={job}",
            f"tracking.uri={uri}"]  # fmt: skip
    proc = subprocess.Popen([sys.executable, "-m", "cps_bench.run", *args], cwd=tmp_path,
                            env={**os.environ, **ENV}, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        _wait_for(lambda: (job / "checkpoint.prev.pt").is_file(), 300, "two checkpoints", proc)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    state = json.loads((job / "job.json").read_text())
    rid = state["run_id"]
    assert state["status"] == "RUNNING"  # as SIGKILL leaves it
    ckpt = torch.load(job / "checkpoint.pt", weights_only=True)
    frame, spent = ckpt["loops"][0]["frames"], ckpt["spent"]  # a seed set of one
    assert 0 < frame < 24000 and spent["train_time_s"] > 0
    again = cli(*args, "train.resume=true", cwd=tmp_path, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    out = again.stdout
    assert f"ended the job left RUNNING in {job} and MLflow run {rid} as KILLED" in out
    assert f"continuing MLflow run {rid} (train.resume=true)" in out
    assert f"resuming from {job / 'checkpoint.pt'} at frame {frame} of 24000" in out
    (r,) = all_runs(uri)
    assert r.info.run_id == rid and r.info.status == "FINISHED"
    assert r.data.tags["cps_bench.resumed_from_frame"] == str(frame)
    from mlflow.tracking import MlflowClient

    steps = [m.step for m in MlflowClient(uri).get_metric_history(rid, "train/mse")]
    assert steps == sorted(set(steps)) and steps[0] <= frame < steps[-1] == 24000
    timing = json.loads((job / "timing.json").read_text())
    assert timing["train_time_s"] > spent["train_time_s"]
    assert timing["train_cpu_s"] > spent["train_cpu_s"]
    assert json.loads((job / "job.json").read_text())["status"] == "FINISHED"


# --------------------------------------------------------------------------- signals


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_ends_a_run_killed_in_one_line(tmp_path, sig):
    """SIGINT (Ctrl-C) or SIGTERM (a launcher's timeout) while a run trains: one line, exit
    2, no traceback; job.json and the MLflow run KILLED; the checkpoint kept."""
    uri = fresh_store(tmp_path)
    job = tmp_path / "job"
    proc = subprocess.Popen(
        [sys.executable, "-m", "cps_bench.run", "algo=ppo", "debug=smoke",
         "train.total_frames=48000", f"hydra.run.dir={job}", f"tracking.uri={uri}"],
        cwd=tmp_path, env={**os.environ, **ENV}, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        _wait_for(lambda: (job / "checkpoint.pt").is_file(), 300, "a checkpoint", proc)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 2, err[-3000:]
    name = signal.Signals(sig).name
    state = json.loads((job / "job.json").read_text())
    assert the_line(err) == (
        f"error: interrupted by {name}: pid__ppo__lya__s0 stopped, its job.json and MLflow run "
        f"{state['run_id']} marked KILLED; kept in {job}: checkpoint.pt; continue it with "
        "train.resume=true"
    )
    assert "Traceback" not in out
    assert state["status"] == "KILLED" and state["fault"] == "interrupted"
    (r,) = all_runs(uri)
    assert r.info.status == "KILLED"
    assert r.data.tags["cps_bench.killed_reason"] == f"interrupted by {name}"


@pytest.mark.slow
def test_sigint_to_a_sweep_ends_it_killed_in_one_line_then_resumes(tmp_path):
    """Ctrl-C (SIGINT to the process group) during job 1 of a three-job sweep: one line, exit
    2, no traceback; job 0 FINISHED, job 1 KILLED (job.json and run), job 2 not started, the
    parent KILLED, nothing RUNNING; ``sweep.resume=true`` then runs jobs 1 and 2 only."""
    uri = fresh_store(tmp_path)
    sweep_dir = tmp_path / "sweep"
    args = ["-m", "controller=pid,koopman,mpc", "algo=none", "eval.episodes=16",
            f"tracking.uri={uri}", f"hydra.sweep.dir={sweep_dir}"]  # fmt: skip
    proc = subprocess.Popen(
        [sys.executable, "-m", "cps_bench.run", *args], cwd=tmp_path, env={**os.environ, **ENV},
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    try:
        _wait_for(lambda: (s := _job_state(sweep_dir, "1")) and s.get("run_id"), 300, "job 1", proc)
        time.sleep(1.0)
        os.killpg(proc.pid, signal.SIGINT)  # as Ctrl-C in a terminal
        out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 2, err[-3000:]
    client, parents, children = runs_by_status(uri)
    line = the_line(err)
    assert line == (
        f"error: interrupted by SIGINT: the sweep in {sweep_dir} stopped (1 FINISHED, 1 KILLED, "
        f"1 not started); its parent run {parents[0].info.run_id} KILLED; continue it with the "
        "same command and sweep.resume=true"
    )
    assert "Traceback" not in out
    assert _job_state(sweep_dir, "0")["status"] == "FINISHED"
    assert _job_state(sweep_dir, "1")["status"] == "KILLED"
    assert not list(sweep_dir.glob("2_*"))
    assert [p.info.status for p in parents] == ["KILLED"]
    status = {r.info.run_name: r.info.status for r in children}
    assert status == {"pid__none__lya__s0": "FINISHED", "koopman__none__lya__s0": "KILLED"}
    again = cli(*args, "sweep.resume=true", cwd=tmp_path, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    assert again.stdout.count("already FINISHED: skipped") == 1
    client, parents, children = runs_by_status(uri)
    assert [p.info.status for p in parents] == ["FINISHED"]
    assert sorted(r.info.status for r in children) == ["FINISHED"] * 3 + ["KILLED"]


# --------------------------------------------------------------------------- the store


def test_a_fresh_store_is_created_under_the_file_lock(tmp_path):
    """While another process holds ``<db>.lock`` (creating the store), a first client of the
    store waits for it; the store then works (concurrent first use: store_race.py)."""
    import fcntl

    from cps_bench.records import tracking

    db = tmp_path / "mlflow.db"
    uri = f"sqlite:///{db}"
    opened = threading.Event()
    with open(tmp_path / "mlflow.db.lock", "a") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        worker = threading.Thread(target=lambda: (tracking._client(uri), opened.set()))
        worker.start()
        assert not opened.wait(1.0)  # blocked on the lock: no migration meanwhile
        assert not db.exists()
        fcntl.flock(held, fcntl.LOCK_UN)
    worker.join(60)
    assert opened.is_set() and db.is_file()
    with tracking.Tracker(uri, "e", "run") as tr:
        tr.log_metrics({"x": 1.0})
    assert tr.status == "FINISHED"


@pytest.mark.slow
def test_two_processes_on_a_fresh_store_ten_times(tmp_path):
    """Two processes opening a new sqlite store at the same moment, 10 rounds: every process
    exits 0 and every run is FINISHED, 10 of 10 (experiments/store_race.py)."""
    sys.path.insert(0, str(REPO / "experiments"))
    try:
        import store_race
    finally:
        sys.path.pop(0)
    out = tmp_path / "race.json"
    assert store_race.main(["--rounds", "10", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["ok"] == 10


# --------------------------------------------------------------------------- the report


def _finished_sweep(root: Path, uri: str, status: str = "FINISHED") -> Path:
    """Two finished jobs as a sweep leaves them: files, job.json and an MLflow run each
    (the KPIs as metrics and kpis.csv as an artifact); the second run ends ``status``."""
    from cps_bench.records import jobs, tracking
    from tests.report.test_report import _write_job

    for i, c in enumerate(("pid", "mpc")):
        d = root / f"{i}_{c}_none"
        _write_job(d, c, "none", "lya", 0, traj=False)
        kpis = {}
        with (d / "eval" / "kpis.csv").open() as f:
            import csv

            for row in csv.DictReader(f):
                sc = row.pop("scenario")
                kpis.update({f"kpi/{sc}/{k}": float(v) for k, v in row.items()})
        import yaml

        params = yaml.safe_load((d / ".hydra" / "config.yaml").read_text())  # as a job logs
        with tracking.Tracker(uri, "cps_bench", f"{c}__none__lya__s0", params=params) as tr:
            tr.log_metrics(kpis)
            tr.log_artifact(d / "eval" / "kpis.csv", "eval")
            tr.log_artifacts(d / ".hydra", "config")
        if i == 1 and status != "FINISHED":
            tracking.end_run(uri, tr.run_id, status)
        jobs.write_state(d, status="FINISHED", run_id=tr.run_id, uri=uri)
    return root


def test_report_rebuilds_a_finished_job_from_its_run(tmp_path, capsys, monkeypatch):
    """A job whose kpis.csv is damaged is rebuilt from its FINISHED MLflow run: the report's
    tables are those of the intact sweep, the job listed as rebuilt, exit 0."""
    from cps_bench.records import jobs, tracking
    from cps_bench.report import build as report
    from cps_bench.report import rebuild as report_rebuild

    uri = fresh_store(tmp_path)
    sweep = _finished_sweep(tmp_path / "sweep", uri)
    intact = report.build_report(sweep, tmp_path / "intact", n_boot=50)
    assert intact.n_jobs == 2 and not intact.missing
    mpc = report.load_job(sweep / "1_mpc_none")
    kpis = sweep / "1_mpc_none" / "eval" / "kpis.csv"
    lines = kpis.read_text().splitlines(keepends=True)
    kpis.write_text("".join(lines[:3]) + lines[3][:30])  # cut mid-row
    with pytest.raises(ValueError, match="another number of cells"):
        report.read_kpis(kpis)
    assert report.main([str(sweep), "--out", str(tmp_path / "o"), "--n-boot", "50"]) == 0
    out = capsys.readouterr().out
    assert "jobs read: 2, skipped: 0" in out and "rebuilt 1_mpc_none: " in out
    assert "rebuilt from its FINISHED MLflow run" in out
    for name in ("kpis.csv", "paired.csv"):
        assert (tmp_path / "o" / name).read_bytes() == (tmp_path / "intact" / name).read_bytes()
    md = (tmp_path / "o" / "kpis.md").read_text()
    assert "## Jobs rebuilt from MLflow" in md and "1_mpc_none" in md
    # no kpis.csv, a damaged config, no artifacts: from the run's metrics and params, the same
    kpis.unlink()
    (sweep / "1_mpc_none" / ".hydra" / "config.yaml").write_text("{{{ not yaml")
    monkeypatch.setattr(tracking, "download_artifact", lambda *a, **k: None)
    job, rid = report_rebuild.rebuild(sweep / "1_mpc_none", "gone", report.load_job)
    assert rid == jobs.read_state(sweep / "1_mpc_none")["run_id"]
    assert (job.controller, job.algo, job.seed) == ("mpc", "none", 0)
    as_text = lambda kpis: {sc: {k: repr(v) for k, v in r.items()} for sc, r in kpis.items()}  # noqa: E731  (NaN == NaN)
    assert as_text(job.kpis) == as_text(mpc.kpis)


def test_report_names_the_missing_jobs_and_exits_non_zero(tmp_path, capsys):
    """A damaged job whose run is not FINISHED cannot be rebuilt: the report names it in one
    line and exits 2; ``--allow-missing`` accepts it (exit 0, the report of the others)."""
    from cps_bench.report import build as report

    uri = fresh_store(tmp_path)
    sweep = _finished_sweep(tmp_path / "sweep", uri, status="FAILED")
    (sweep / "1_mpc_none" / "eval" / "kpis.csv").write_bytes(b"\xff\xfe garbage")
    assert report.main([str(sweep), "--n-boot", "20"]) == 2
    err = capsys.readouterr().err
    assert the_line(err).startswith(
        "error: 1 job missing from the report: 1_mpc_none (unreadable: "
    )
    assert "its MLflow run " in err and "is not FINISHED); --allow-missing accepts it" in err
    assert report.main([str(sweep), "--n-boot", "20", "--allow-missing"]) == 0
    assert capsys.readouterr().err == ""
    assert "## Skipped jobs" in (sweep / "report" / "kpis.md").read_text()
