"""``make ui`` / ``cps-bench ui``: the MLflow UI, opened on the comparison.

MLflow 3 opens an experiment in its GenAI mode, with one collapsed row per sweep. This
command first tags the experiment as a model-training one (``mlflow.experimentKind``)
and stores a shared view of its runs table (an experiment tag
``mlflow.sharedViewState.<key>``, MLflow's "share view" mechanism): the job runs of the
latest sweep, sorted by ``kpi/all/mse``, with the KPI columns and the compared
parameters, in this order (:func:`metric_columns`): the MSE, the held-out MSE, the ReI and
the training time first, then the other KPIs, the held-out ReI, the compute costs and the
parameters (the view's ``columnOrder``, which MLflow 3.18 applies to the runs table; without
it the table orders metric columns alphabetically). Then it prints (and, where a browser
exists, opens) that view's URL and serves the UI.

MLflow 3.18's runs table shows a metric's value as logged (all its digits; only the
compare-runs page and the plots round, to 3 decimals below 10, 2 below 100, 1 above): a view
cannot set a precision, and the logged metrics keep full precision. The view shows the
run's description after the first columns: the ``all`` row's KPIs at 3 significant digits
(:func:`cps_bench.run.kpi_line`).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import webbrowser
from pathlib import Path

from cps_bench.records import tracking

VIEW_KEY = "cps_bench_kpis"
DESCRIPTION = "attributes.`Description`"  # the runs table's column of mlflow.note.content
PARAMS = ("controller.name", "algo.name", "reward.name", "seed")
FIRST = (("all", "mse"), ("all_heldout", "mse"), ("all", "rei"), ("all", "train_time_s"))
"""The columns the table opens with: ``(kpis.csv row, KPI)``."""
SHOWN = ("mse", "iae", "du", "rei", "mam", "t_rec_s", "recovered")  # what a user compares
HELDOUT = ("mse", "rei")  # of the all_heldout row
COMPUTE = (
    "train_time_s",
    "step_time_max_ms",
    "step_time_mean_ms",
    "step_time_p99_ms",
    "train_cpu_s",
    "cpu_pct",
)


def kpi_keys() -> list[str]:
    """The KPI columns shown: error and resilience first, then compute cost.

    Only columns of ``eval/kpis.csv`` (the one KPI-column definition) are kept.
    """
    from cps_bench.evaluation import kpi

    columns = getattr(kpi, "KPI_COLUMNS", None)
    if columns is None:
        from cps_bench.evaluation.evaluate import KPI_COLUMNS as columns
    return [c for c in (*SHOWN, *COMPUTE) if c in columns]


def metric_columns(kpis: list[str]) -> list[str]:
    """The metric keys shown, in order: :data:`FIRST`, then the ``all`` row's other ``kpis``
    but the compute costs, the ``all_heldout`` row's :data:`HELDOUT`, the compute costs
    (each once, only KPIs in ``kpis``)."""
    keys = [f"kpi/{row}/{k}" for row, k in FIRST if k in kpis]
    keys += [f"kpi/all/{k}" for k in kpis if k not in COMPUTE]
    keys += [f"kpi/all_heldout/{k}" for k in HELDOUT if k in kpis]
    keys += [f"kpi/all/{k}" for k in kpis if k in COMPUTE]
    return list(dict.fromkeys(keys))


def view_state(parent: str | None, kpis: list[str]) -> dict:
    """The runs-table view: the sweep's job runs, KPI columns (:func:`metric_columns`, then the
    parameters), best ``all.mse`` first."""
    col = lambda kind, key: f"{kind}.`{key}`"  # noqa: E731  (MLflow's column key format)
    metrics = [col("metrics", k) for k in metric_columns(kpis)]
    n = sum(1 for row, k in FIRST if k in kpis)
    # the run's description (its all-row KPIs at 3 significant digits) after the first ones
    columns = [*metrics[:n], DESCRIPTION, *metrics[n:], *(col("params", p) for p in PARAMS)]
    return {
        "searchFilter": f"tags.mlflow.parentRunId = '{parent}'" if parent else "",
        "orderByKey": col("metrics", "kpi/all/mse"),
        "orderByAsc": True,
        "startTime": "ALL",
        "lifecycleFilter": "Active",
        "selectedColumns": columns,
        "columnOrder": columns,
        "runListHidden": False,
        "viewMaximized": False,
    }


def latest_parent(client, exp_id: str) -> str | None:
    """The newest sweep parent run of the experiment (a run without a parent)."""
    for run in client.search_runs([exp_id], order_by=["attributes.start_time DESC"]):
        if tracking.PARENT_RUN_TAG not in run.data.tags:
            return run.info.run_id
    return None


def prepare_view(uri: str, experiment: str, host: str, port: int) -> str:
    """Tag the experiment (model-training mode, shared view); return the view's URL."""
    from cps_bench.runner.sweep import EXPERIMENT_KIND

    exp_id = tracking.experiment_id(uri, experiment, EXPERIMENT_KIND)
    client = tracking._client(uri)
    state = view_state(latest_parent(client, exp_id), kpi_keys())
    client.set_experiment_tag(exp_id, f"mlflow.sharedViewState.{VIEW_KEY}", json.dumps(state))
    return f"http://{host}:{port}/#/experiments/{exp_id}/runs?viewStateShareKey={VIEW_KEY}"


def _open_later(url: str) -> None:
    if not (os.environ.get("DISPLAY") or sys.platform == "darwin"):
        return
    threading.Timer(3.0, lambda: webbrowser.open(url)).start()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cps-bench ui", description=__doc__)
    parser.add_argument("--uri", default="", help="tracking URI (default: the project store)")
    parser.add_argument("--experiment", default="cps_bench")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=5000)
    parser.add_argument("--no-serve", action="store_true", help="print the URL only")
    args = parser.parse_args(argv)
    uri = args.uri or tracking.default_uri()
    why = tracking.check_uri(uri)
    if why is not None:
        print(f"error: tracking.uri={uri} is not allowed: {why}", file=sys.stderr)
        return 2
    url = prepare_view(uri, args.experiment, args.host, args.port)
    print(f"[cps_bench] the runs of the latest sweep, with their KPIs: {url}", flush=True)
    if args.no_serve:
        return 0
    _open_later(url)
    mlflow = Path(sys.executable).parent / "mlflow"
    cmd = [str(mlflow), "ui", "--backend-store-uri", uri, "--host", args.host, "--workers", "1"]
    return subprocess.call([*cmd, "--port", str(args.port)])


if __name__ == "__main__":
    sys.exit(main())
