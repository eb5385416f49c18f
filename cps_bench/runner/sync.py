"""``cps-bench sync <sweep dir>``: log what a sweep could not log, later.

When the tracking server goes away during a sweep the jobs finish all the same: their
files stay in their job directories and each ``job.json`` lists what was not logged.
This command, run once the server is back, gives every finished job of the sweep its
run — created under the sweep's parent if it never reached the store — with the KPIs,
timings, training curves, description and artifacts from the job's files, ends it
FINISHED, and ends the parent. It is idempotent: metrics already in a run are not
logged again, artifacts already there are not copied again, synced jobs are skipped.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

from omegaconf import OmegaConf

from cps_bench.evaluation import traj_summary
from cps_bench.records import atomic, jobs, tracking


def _kpi_metrics(job_dir: Path) -> tuple[dict[str, float], dict]:
    metrics, all_row = {}, {}
    with (job_dir / "eval" / "kpis.csv").open() as f:
        for row in csv.DictReader(f):
            sc = row.pop("scenario")
            values = {k: float(v) for k, v in row.items() if v != ""}
            metrics.update({f"kpi/{sc}/{k}": v for k, v in values.items()})
            if sc == "all":
                all_row = values
    timing = job_dir / "timing.json"
    if timing.is_file():
        t = json.loads(timing.read_text())
        for k in ("wall_time_s", "eval_time_s", "tracking_overhead_s"):
            if k in t:
                metrics[f"job/{k}"] = float(t[k])
    return metrics, all_row


def _curves(job_dir: Path) -> dict[str, list[tuple[int, float]]]:
    path = job_dir / "train" / "curves.csv"
    out: dict[str, list[tuple[int, float]]] = {}
    if path.is_file():
        with path.open() as f:
            for row in csv.DictReader(f):
                out.setdefault(row["name"], []).append((int(row["frames"]), float(row["value"])))
    return out


def _artifacts(job_dir: Path) -> list[tuple[Path, str | None, str]]:
    """``(local path, artifact folder, artifact path)`` of a job's files, as a run logs them."""
    items = []
    for sub, folder in (("eval", "eval"), ("plots", "plots"), (".hydra", "config")):
        for f in sorted((job_dir / sub).glob("*")) if (job_dir / sub).is_dir() else []:
            # the report's cache and a killed writer's temporary files: not logged
            if not f.name.endswith(traj_summary.SUFFIX) and not atomic.is_temp(f):
                items.append((f, folder, f"{folder}/{f.name}"))
    if (job_dir / "train" / "curves.csv").is_file():
        items.append((job_dir / "train" / "curves.csv", "train", "train/curves.csv"))
    if (job_dir / "policy.pt").is_file():
        items.append((job_dir / "policy.pt", None, "policy.pt"))
    return items


def _find_or_create_run(client, uri: str, state: dict, job_dir: Path, parent: str | None) -> str:
    from mlflow.exceptions import MlflowException

    from cps_bench.runner.job_steps import job_tags

    rid = state.get("run_id")
    if rid:
        try:
            client.get_run(rid)
            return rid
        except MlflowException:
            pass
    cfg = OmegaConf.load(job_dir / ".hydra" / "config.yaml")  # the job's composed config
    exp_id = tracking.experiment_id(uri, cfg.tracking.experiment)
    found = client.search_runs(
        [exp_id], filter_string=f"tags.job_dir = '{job_dir}'", max_results=50
    )
    found = [r for r in found if r.data.tags.get("config_hash") == state.get("config_hash")]
    if found:
        return found[0].info.run_id
    tags = {**job_tags(cfg, job_dir, state.get("config_hash", "")), "cps_bench.synced_later": "1"}
    for k in ("host", "pid", "pid_started"):
        tags[k] = str(state.get(k, tags[k]))
    params = tracking.flatten(OmegaConf.to_container(cfg, resolve=True))
    with tracking.Tracker(uri, cfg.tracking.experiment, state.get("name", job_dir.name),
                          params=params, tags=tags, parent_run_id=parent) as tr:  # fmt: skip
        rid = tr.run_id
    return rid


def sync_job(uri: str, job_dir: Path, state: dict, parent: str | None) -> str:
    """Log a finished job's files into its run (created if missing); return the run id."""
    from mlflow.entities import Metric

    client = tracking._client(uri)
    rid = _find_or_create_run(client, uri, state, job_dir, parent)
    jobs.write_state(job_dir, run_id=rid)
    run = client.get_run(rid)
    have = set(run.data.metrics)
    metrics, all_row = _kpi_metrics(job_dir)
    now = int(time.time() * 1000)
    objs = [Metric(k, v, now, 0) for k, v in metrics.items() if k not in have]
    objs += [
        Metric(k, v, now, s) for k, pts in _curves(job_dir).items() if k not in have for s, v in pts
    ]
    for i in range(0, len(objs), tracking.MAX_METRICS_PER_BATCH):
        client.log_batch(rid, metrics=objs[i : i + tracking.MAX_METRICS_PER_BATCH])
    present = {a.path for folder in ("", "eval", "plots", "config", "train")
               for a in client.list_artifacts(rid, folder or None)}  # fmt: skip
    for local, folder, art in _artifacts(job_dir):
        if art not in present:
            client.log_artifact(rid, str(local), folder)
    from cps_bench.runner.job_steps import kpi_line

    tags = {"mlflow.note.content": kpi_line(all_row), "cps_bench.synced": time.strftime("%c")}
    tracking.log_to_run(uri, rid, tags=tags)
    if tracking.KILLED_REASON_TAG in run.data.tags:
        client.delete_tag(rid, tracking.KILLED_REASON_TAG)
    client.set_terminated(rid, "FINISHED")
    jobs.write_state(job_dir, synced=True, not_logged=[])
    return rid


def sync_sweep(sweep_dir: Path, uri: str | None = None) -> tuple[int, int]:
    """Sync every finished job of ``sweep_dir``; ``(synced now, already synced)``."""
    from cps_bench.runner.sweep import SWEEP_FILE, parent_run_id_file

    info = json.loads((sweep_dir / SWEEP_FILE).read_text())
    uri = uri or info["uri"]
    parent = parent_run_id_file(sweep_dir)
    done = already = 0
    states = jobs.states(sweep_dir)
    for name, state in jobs.run_states(sweep_dir).items():
        if state.get("status") not in jobs.DONE:
            continue
        if state.get("synced", True) and state.get("run_id"):
            already += 1
            continue
        rid = sync_job(uri, sweep_dir / name, state, parent)
        print(f"[cps_bench] synced {name} -> run {rid}", flush=True)
        done += 1
    if parent is not None:
        report = sweep_dir / "report"
        present = {a.path for a in tracking._client(uri).list_artifacts(parent, "report")}
        if report.is_dir() and not present:
            tracking.log_to_run(uri, parent, artifacts_dir=report, artifact_path="report")
        ok = all(s.get("status") in jobs.DONE for s in states.values())
        ok = ok and len(states) == int(info.get("jobs", len(states)))
        tracking.end_run(uri, parent, "FINISHED" if ok else "FAILED")
    return done, already


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cps-bench sync", description=__doc__)
    parser.add_argument("sweep_dir", type=Path)
    parser.add_argument("--uri", default=None, help="tracking URI (default: the sweep's)")
    args = parser.parse_args(argv)
    from cps_bench.runner.sweep import SWEEP_FILE

    if not (args.sweep_dir / SWEEP_FILE).is_file():
        print(f"error: sweep_dir={args.sweep_dir} is not allowed: no {SWEEP_FILE} in it "
              "(not a cps_bench sweep directory)", file=sys.stderr)  # fmt: skip
        return 2
    uri = args.uri or json.loads((args.sweep_dir / SWEEP_FILE).read_text())["uri"]
    why = tracking.check_uri(uri)
    if why is not None:
        print(f"error: tracking.uri={uri} is not allowed: {why}", file=sys.stderr)
        return 2
    done, already = sync_sweep(args.sweep_dir, uri)
    print(f"[cps_bench] {done} jobs synced, {already} already in {uri}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
