"""``make ui``: the view of the runs table, checked in a real headless browser (chromium)."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys

import pytest

from cps_bench import ui
from tests.test_faults import _stop, _wait_for
from tests.test_sweep import _free_port, runs_by_status, sweep


def test_view_state_filters_the_sweep_and_selects_kpi_columns():
    state = ui.view_state("abc", ["mse", "rei"])
    assert state["searchFilter"] == "tags.mlflow.parentRunId = 'abc'"
    assert state["orderByKey"] == "metrics.`kpi/all/mse`" and state["orderByAsc"] is True
    assert state["selectedColumns"][-2:] == ["metrics.`kpi/all/mse`", "metrics.`kpi/all/rei`"]
    assert "params.`controller.name`" in state["selectedColumns"]
    keys = ui.kpi_keys()
    assert keys[0] == "mse" and "cpu_pct" in keys and "step_time_max_ms" in keys


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.slow
@pytest.mark.skipif(_chromium() is None, reason="chromium not installed: apt-get install chromium")
def test_browser_shows_job_runs_and_kpi_columns(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    proc = sweep("controller=pid,mpc", "algo=none", "eval.episodes=1", f"tracking.uri={uri}",
                 f"hydra.sweep.dir={tmp_path}/sweep", cwd=tmp_path)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    port = _free_port()
    out = subprocess.run(
        [sys.executable, "-m", "cps_bench.ui", "--uri", uri, "--port", str(port), "--no-serve"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    url = re.search(r"http://\S+", out.stdout).group(0)
    client, parents, children = runs_by_status(uri)
    exp = client.get_experiment_by_name("cps_bench")
    assert exp.tags["mlflow.experimentKind"] == "custom_model_development"
    shared = json.loads(exp.tags[f"mlflow.sharedViewState.{ui.VIEW_KEY}"])
    assert parents[0].info.run_id in shared["searchFilter"]
    assert url.endswith(f"/#/experiments/{exp.experiment_id}/runs?viewStateShareKey={ui.VIEW_KEY}")
    server = subprocess.Popen(
        [sys.executable, "-m", "mlflow", "ui", "--backend-store-uri", uri, "--host",
         "127.0.0.1", "--port", str(port), "--workers", "1"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    try:
        from cps_bench.tracking import check_uri

        _wait_for(lambda: check_uri(f"http://127.0.0.1:{port}") is None, 120, "mlflow ui")
        page = subprocess.run(
            [_chromium(), "--headless", "--no-sandbox", "--disable-gpu",
             "--disable-dev-shm-usage", "--window-size=1600,1000",
             "--virtual-time-budget=30000", "--dump-dom", url],
            capture_output=True, text=True, timeout=240,
        ).stdout  # fmt: skip
    finally:
        _stop(server)
    assert "pid__none__lya__s0" in page and "mpc__none__lya__s0" in page, page[-2000:]
    columns = set(re.findall(r'col-id="(metrics\.`kpi/all/[a-z_]+`)"', page))
    assert "metrics.`kpi/all/mse`" in columns, columns
    assert "Sort: kpi/all/mse" in page
    assert "Send your first trace" not in page  # not the GenAI landing page
    assert parents[0].info.run_name not in page  # the filter shows the job runs only
