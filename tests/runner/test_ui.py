"""``make ui``: the view of the runs table, checked in a real headless browser (chromium)."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from cps_bench.runner import ui
from tests.records.test_faults import _stop, _wait_for
from tests.runner.test_sweep import _free_port, runs_by_status, sweep
from tests.stores import fresh_store

FIRST = [
    "metrics.`kpi/all/mse`",
    "metrics.`kpi/all_heldout/mse`",
    "metrics.`kpi/all/rei`",
    "metrics.`kpi/all/train_time_s`",
]


def test_view_state_filters_the_sweep_and_orders_the_kpi_columns():
    state = ui.view_state("abc", ui.kpi_keys())
    assert state["searchFilter"] == "tags.mlflow.parentRunId = 'abc'"
    assert state["orderByKey"] == "metrics.`kpi/all/mse`" and state["orderByAsc"] is True
    cols = state["columnOrder"]
    assert cols == state["selectedColumns"] and len(set(cols)) == len(cols)
    assert cols[:5] == [*FIRST, ui.DESCRIPTION]  # then the rest
    assert cols.index("metrics.`kpi/all/iae`") < cols.index("metrics.`kpi/all_heldout/rei`")
    assert cols.index("metrics.`kpi/all_heldout/rei`") < cols.index("metrics.`kpi/all/cpu_pct`")
    assert cols[-4:] == [f"params.`{p}`" for p in ui.PARAMS]
    keys = ui.kpi_keys()
    assert keys[0] == "mse" and {"cpu_pct", "step_time_max_ms", "train_time_s"} <= set(keys)
    short = ui.view_state(None, ["rei", "mse"])["columnOrder"]  # only KPIs it is given
    assert short[:4] == ["metrics.`kpi/all/mse`", "metrics.`kpi/all_heldout/mse`",
                         "metrics.`kpi/all/rei`", ui.DESCRIPTION]  # fmt: skip
    assert "metrics.`kpi/all/train_time_s`" not in short


@pytest.fixture(scope="module")
def ui_sweep(tmp_path_factory):
    """A two-job baseline sweep into its own store: ``(tmp dir, uri)``."""
    tmp_path = tmp_path_factory.mktemp("ui")
    uri = fresh_store(tmp_path)
    proc = sweep("controller=pid,mpc", "algo=none", "eval.episodes=1", f"tracking.uri={uri}",
                 f"hydra.sweep.dir={tmp_path}/sweep", cwd=tmp_path)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    return tmp_path, uri


@pytest.mark.slow
def test_the_parent_run_carries_the_report(ui_sweep):
    tmp_path, uri = ui_sweep
    client, parents, _ = runs_by_status(uri)
    arts = {a.path for a in client.list_artifacts(parents[0].info.run_id, "report")}
    report = tmp_path / "sweep" / "report"
    assert {"report/kpis.md", "report/claims.md", "report/kpis.csv"} <= arts, arts
    figures = {f"report/{p.name}" for p in report.glob("*.png")}
    assert figures and figures <= arts, (figures, arts)
    logged = client.download_artifacts(parents[0].info.run_id, "report/claims.md", str(tmp_path))
    assert Path(logged).read_bytes() == (report / "claims.md").read_bytes()


def _header_order(page: str) -> list[str]:
    """The runs table's scrolled header columns (col-id: metrics, parameters, the description)
    by their position on screen (the DOM holds those in the window only, in no order)."""
    cells = []
    for tag in re.findall(r'<div[^>]*class="[^"]*ag-header-cell[^"]*"[^>]*>', page):
        cid = re.search(r'col-id="([^"]+)"', tag)
        left = re.search(r"left: ?(-?[\d.]+)px", tag)
        shown = cid and (
            cid.group(1).startswith(("metrics.", "params.")) or cid.group(1) == ui.DESCRIPTION
        )
        if shown and left:  # not the pinned ones (the run name, its date: another container)
            cells.append((float(left.group(1)), cid.group(1)))
    return [c for _, c in sorted(cells)]


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.slow
@pytest.mark.skipif(_chromium() is None, reason="chromium not installed: apt-get install chromium")
def test_browser_shows_job_runs_and_kpi_columns_in_order(ui_sweep):
    tmp_path, uri = ui_sweep
    port = _free_port()
    out = subprocess.run(
        [sys.executable, "-m", "cps_bench.runner.ui", "--uri", uri, "--port", str(port), "--no-serve"],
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
        from cps_bench.records.tracking import check_uri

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
    order = _header_order(page)  # the columns the window shows, left to right
    assert order[:5] == [*FIRST, ui.DESCRIPTION], order
    assert "metrics.`kpi/all/cpu_pct`" not in order[:8]  # not alphabetical any more
    assert "all: mse=" in page  # the description: the KPIs at 3 significant digits
    assert "Sort: kpi/all/mse" in page
    assert "Send your first trace" not in page  # not the GenAI landing page
    assert parents[0].info.run_name not in page  # the filter shows the job runs only
