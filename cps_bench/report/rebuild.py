"""A job the report cannot read from its files, rebuilt from its FINISHED MLflow run.

A job that finished logged its KPIs twice: ``eval/kpis.csv`` and, in its MLflow run, the
file as the artifact ``eval/kpis.csv`` and every value as the metric
``kpi/<scenario>/<kpi>``. When the local file is unreadable (damaged, cut short, deleted)
and the job's ``job.json`` names a run that is FINISHED, the report reads the artifact (the
same bytes), or else the metrics (the same floats), and its configuration from
``.hydra/config.yaml``, the run's ``config/config.yaml`` artifact or its params. Nothing
is written into the job's directory. A job that cannot be rebuilt stays missing: the
report names it and its command exits non-zero (:func:`cps_bench.report.build.main`).
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import yaml

from cps_bench.records import jobs


def _readable_yaml(path: Path) -> bool:
    try:
        return isinstance(yaml.safe_load(path.read_text()), dict)
    except (OSError, ValueError, yaml.YAMLError):
        return False


def _kpis_from_metrics(metrics: dict[str, float], columns: list[str]) -> str:
    """``eval/kpis.csv`` text from the run's ``kpi/<scenario>/<kpi>`` metrics."""
    rows: dict[str, dict[str, float]] = {}
    for key, value in metrics.items():
        parts = key.split("/")
        if len(parts) == 3 and parts[0] == "kpi":
            rows.setdefault(parts[1], {})[parts[2]] = value
    keys = [c for c in columns if any(c in r for r in rows.values())]
    keys += sorted({k for r in rows.values() for k in r} - set(keys))
    lines = [",".join(["scenario", *keys])]
    for sc, row in rows.items():
        cells = [repr(v) if math.isfinite(v := row.get(k, math.nan)) else "nan" for k in keys]
        lines.append(",".join([sc, *cells]))
    return "\n".join(lines) + "\n"


def _config_from_params(params: dict[str, str]) -> str:
    """A nested config (YAML text) from the run's flattened params."""
    nested: dict = {}
    for key, value in params.items():
        node = nested
        *head, last = key.split(".")
        for part in head:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                break
        else:
            try:
                node[last] = yaml.safe_load(value)
            except yaml.YAMLError:
                node[last] = value
    return yaml.safe_dump(nested)


def rebuild(job_dir: Path, why: str, load_job):
    """``(job, run_id)`` of ``job_dir`` from its FINISHED MLflow run, or ``(None, reason)``.

    ``why``: why the files could not be read; ``load_job(job_dir, kpis_path=, cfg_path=)``
    reads the rebuilt files (:func:`cps_bench.report.build.load_job`).
    """
    from cps_bench.evaluation.kpi import KPI_COLUMNS
    from cps_bench.evaluation.kpi_detection import DETECTION_KEYS, ISOLATION_KEYS
    from cps_bench.records import tracking

    state = jobs.read_state(job_dir) or {}
    rid, uri = state.get("run_id"), state.get("uri")
    if state.get("status") not in jobs.DONE:
        return None, f"{why}; its job.json is {state.get('status', 'missing')}, not FINISHED"
    if not rid or not uri:
        return None, f"{why}; no MLflow run to rebuild it from (tracking off)"
    if tracking.check_uri(uri) is not None:
        return None, f"{why}; its MLflow store {uri} is unreachable"
    run = tracking.finished_run(uri, rid)
    if run is None:
        return None, f"{why}; its MLflow run {rid} is not FINISHED"
    with tempfile.TemporaryDirectory(prefix="cps_bench_rebuild_") as tmp:
        tmp = Path(tmp)
        kpis = tracking.download_artifact(uri, rid, "eval/kpis.csv", tmp / "a")
        if kpis is None or not kpis.read_text().strip():
            kpis = tmp / "kpis.csv"
            kpis.write_text(
                _kpis_from_metrics(run["metrics"], [*KPI_COLUMNS, *DETECTION_KEYS, *ISOLATION_KEYS])
            )
        cfg = job_dir / ".hydra" / "config.yaml"
        if not _readable_yaml(cfg):
            cfg = tracking.download_artifact(uri, rid, "config/config.yaml", tmp / "c")
            if cfg is None or not _readable_yaml(cfg):
                cfg = tmp / "config.yaml"
                cfg.write_text(_config_from_params(run["params"]))
        try:
            job = load_job(job_dir, kpis_path=kpis, cfg_path=cfg)
        except ValueError as exc:
            return None, f"{why}; its MLflow run {rid} does not rebuild it either ({exc})"
    return job, rid
