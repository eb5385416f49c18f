"""Sweep progress, job state and orphan clean-up, in-process (no sweep is launched)."""

from __future__ import annotations

import math
import subprocess
import sys
import time

import pytest

from cps_bench.records import jobs, tracking
from cps_bench.runner import progress


def _job(sweep, name, **state):
    (sweep / name).mkdir(parents=True, exist_ok=True)
    jobs.write_state(sweep / name, name=name, **state)


def test_snapshot_counts_eta_and_best(tmp_path):
    t0 = time.time() - 100
    _job(tmp_path, "0_a", status="FINISHED", started=t0 + 1, ended=t0 + 31, duration_s=30.0,
         mse=0.5)  # fmt: skip
    _job(tmp_path, "1_b", status="FINISHED", started=t0 + 1, ended=t0 + 51, duration_s=50.0,
         mse=0.2)  # fmt: skip
    _job(tmp_path, "2_c", status="FAILED", started=t0 + 2, ended=t0 + 3)
    _job(tmp_path, "3_d", status="RUNNING", started=t0 + 60)
    _job(tmp_path, "4_e", status="FINISHED", ended=t0 - 50, mse=0.1)  # an earlier sweep
    s = progress.snapshot(tmp_path, total=10, t0=t0, parallel=2)
    assert (s.done, s.failed, s.running, s.ended) == (2, 1, 1, 3)
    assert s.eta_s == pytest.approx(7 * 40.0 / 2)  # 7 left x mean 40 s / 2 at once
    assert (s.best_mse, s.best_job) == (0.1, "4_e")  # best over the sweep, earlier jobs too
    line = progress.format_line(s)
    assert line.startswith("[cps_bench] sweep 3/10 jobs (2 done, 1 failed, 1 running)")
    assert "ETA 0:02:20" in line and "best all.mse=0.1 (4_e)" in line
    assert s.metrics()["sweep/eta_s"] == pytest.approx(140.0)
    assert progress.snapshot(tmp_path, total=3, t0=t0).eta_s == 0.0  # nothing left
    # the oracle (controller.oracle=true) is the bound, never the best job of a sweep
    _job(tmp_path, "mpc-oracle__none__lya__s0", status="FINISHED", ended=t0 + 60, mse=0.01)
    s = progress.snapshot(tmp_path, total=10, t0=t0)
    assert (s.best_mse, s.best_job) == (0.1, "4_e") and s.done == 3


def test_no_eta_before_a_job_finished(tmp_path):
    _job(tmp_path, "0_a", status="RUNNING", started=time.time())
    s = progress.snapshot(tmp_path, total=4, t0=time.time() - 5)
    assert math.isnan(s.eta_s) and "ETA ?" in progress.format_line(s)
    assert "sweep/eta_s" not in s.metrics()


def test_one_line_per_change_without_tty(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr("sys.stderr.isatty", lambda: False, raising=False)
    seen = []
    p = progress.SweepProgress(tmp_path, 2, interval=0.05, on_update=seen.append)
    p.t0 = time.time() - 1
    p.update()
    p.update()  # nothing changed: no second line
    _job(tmp_path, "0_a", status="FINISHED", ended=time.time(), duration_s=1.0, mse=0.3)
    p.update()
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2 and "1/2 jobs (1 done, 0 failed" in lines[1]
    assert [s.done for s in seen] == [0, 1]


def test_config_hash_ignores_tracking_only():
    base = {"seed": 0, "plant": {"Ts": 0.1}, "tracking": {"uri": "a"}}
    h = jobs.config_hash(base)
    assert h == jobs.config_hash({**base, "tracking": {"uri": "b"}})
    assert h != jobs.config_hash({**base, "seed": 1})
    assert len(h) == 16


def test_process_alive():
    me = jobs.process_identity()
    assert jobs.process_alive(me["host"], me["pid"], me["pid_started"]) is True
    assert jobs.process_alive(me["host"], me["pid"], "1.0") is False  # a reused pid
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True).stdout.strip()  # fmt: skip
    assert jobs.process_alive(me["host"], dead) is False
    assert jobs.process_alive("another-host", me["pid"]) is None


def test_tracker_notes_what_an_outage_did_not_log(tmp_path, monkeypatch):
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "0")
    with tracking.Tracker("http://127.0.0.1:9", "e", "r", params={"a": 1}) as tr:
        tr.log_metrics({"kpi/all/mse": 1.0})
        tr.log_artifact(tmp_path / "kpis.csv", "eval")
    assert tr.run_id is None and tr.status == "FINISHED"
    assert tr.not_logged == ["the run (params, tags)", "1 metrics (kpi/all/mse, ...)",
                             "artifact kpis.csv"]  # fmt: skip


def test_check_uri(tmp_path):
    assert tracking.check_uri(f"sqlite:///{tmp_path}/new/sub/mlflow.db") is None
    assert tracking.check_uri(f"file://{tmp_path}/store") is None
    assert "scheme must be" in tracking.check_uri("s3://bucket/x")
    t0 = time.perf_counter()
    assert "within 0.5 s" in tracking.check_uri("http://127.0.0.1:9", timeout_s=0.5)
    assert time.perf_counter() - t0 < 5
