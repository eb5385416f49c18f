"""Tracker / store helpers against a temporary sqlite store."""

from __future__ import annotations

from pathlib import Path

import mlflow
import omegaconf
import pytest
from mlflow.tracking import MlflowClient

import cps_bench
from cps_bench.records import tracking
from cps_bench.records.tracking import Tracker


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> tuple[str, Path]:
    """One migrated store for the module (migrations take ~1 s each)."""
    d = tmp_path_factory.mktemp("mlstore")
    uri = f"sqlite:///{d}/mlflow.db"
    tracking.init_store(uri)
    return uri, d


def _status(uri: str, run_id: str) -> str:
    return MlflowClient(uri).get_run(run_id).info.status


def test_limits_match_mlflow():
    from mlflow.utils import validation as v

    assert tracking.MAX_PARAM_VAL_LENGTH <= v.MAX_PARAM_VAL_LENGTH
    assert tracking.MAX_TAG_VAL_LENGTH <= v.MAX_TAG_VAL_LENGTH
    assert tracking.MAX_PARAMS_PER_BATCH <= v.MAX_PARAMS_TAGS_PER_BATCH
    assert tracking.MAX_METRICS_PER_BATCH <= v.MAX_METRICS_PER_BATCH
    assert tracking.MAX_KEY_LENGTH <= v.MAX_ENTITY_KEY_LENGTH


def test_default_uri():
    uri = tracking.default_uri()
    root = Path(cps_bench.__file__).resolve().parents[1]  # the checkout holding the package
    assert uri == f"sqlite:///{root}/mlruns/mlflow.db"
    assert uri.startswith("sqlite:////")  # absolute path
    assert (root / "mlruns").is_dir()
    assert tracking.artifact_root(uri) == root / "mlruns" / "artifacts"
    assert tracking.artifact_root("http://localhost:5000") is None


def test_init_store_twice(tmp_path):
    uri = f"sqlite:///{tmp_path}/sub/mlflow.db"
    tracking.init_store(uri)
    tracking.init_store(uri)
    assert (tmp_path / "sub" / "mlflow.db").is_file()
    assert [e.name for e in MlflowClient(uri).search_experiments()] == ["Default"]


def test_flatten():
    cfg = {"a": {"b": {"c": 1}, "l": [1, 2]}, "x": "s", "n": None, "e": {}, "long": "z" * 7000}
    flat = tracking.flatten(cfg)
    assert flat == {
        "a.b.c": "1",
        "a.l": "[1, 2]",
        "x": "s",
        "n": "None",
        "e": "{}",
        "long": "z" * 6000,
    }
    assert tracking.flatten({"k": 1}, prefix="p") == {"p.k": "1"}
    with pytest.raises(TypeError):
        tracking.flatten([1, 2])


def test_flatten_omegaconf():
    cfg = omegaconf.OmegaConf.create({"a": {"b": 2, "l": [1, {"q": 3}]}, "r": "${a.b}"})
    assert tracking.flatten(cfg) == {"a.b": "2", "a.l": "[1, {'q': 3}]", "r": "2"}


def test_sanitize_key():
    for k in ("kpi/nominal/mse", "train/loss", "a.b-c d:e_f"):
        assert tracking.sanitize_key(k) == k
    assert tracking.sanitize_key("a+b@c") == "a_b_c"
    assert tracking.sanitize_key("/a//b/") == "a/b"
    assert tracking.sanitize_key("a/../b") == "a/__/b"


def test_run_finished_with_params_metrics_artifact(store, tmp_path):
    uri, d = store
    f = tmp_path / "note.txt"
    f.write_text("hello")
    (tmp_path / "dir").mkdir()
    (tmp_path / "dir" / "x.json").write_text("{}")
    params = {"agent": {"lr": 0.001, "layers": [64, 64]}, "seed": 3}
    params.update({f"p{i}": i for i in range(150)})  # > 100 params: several batches
    with Tracker(uri, "exp-a", "run1", params=params, tags={"kind": "test"}) as tr:
        tr.log_metrics({"kpi/nominal/mse": 0.5, "train/loss": 1.25}, step=2)
        tr.log_metrics({"kpi/nominal/mse": 0.25}, step=3)
        tr.log_artifact(f)
        tr.log_artifact(f, artifact_path="sub")
        tr.log_artifacts(tmp_path / "dir", artifact_path="d")
        tr.set_tags({"extra": 1})
        run_id = tr.run_id
        assert tr.active
    assert tr.status == "FINISHED"
    assert tr.overhead_s > 0
    c = MlflowClient(uri)
    run = c.get_run(run_id)
    assert run.info.status == "FINISHED"
    assert run.info.run_name == "run1"
    assert run.data.params["agent.lr"] == "0.001"
    assert run.data.params["agent.layers"] == "[64, 64]"
    assert run.data.params["seed"] == "3"
    assert len(run.data.params) == 153
    assert run.data.metrics == {"kpi/nominal/mse": 0.25, "train/loss": 1.25}
    assert [m.step for m in c.get_metric_history(run_id, "kpi/nominal/mse")] == [2, 3]
    assert run.data.tags["kind"] == "test" and run.data.tags["extra"] == "1"
    assert tracking.PARENT_RUN_TAG not in run.data.tags
    # artifacts live next to the db, not in ./mlartifacts
    art = {a.path for a in c.list_artifacts(run_id)}
    assert art == {"note.txt", "sub", "d"}
    exp = c.get_experiment_by_name("exp-a")
    assert exp.artifact_location == (d / "artifacts" / "exp-a").as_uri()
    assert (d / "artifacts" / "exp-a" / run_id / "artifacts" / "note.txt").read_text() == "hello"
    assert (d / "artifacts" / "exp-a" / run_id / "artifacts" / "d" / "x.json").is_file()
    assert not mlflow.active_run()  # no global state leaks


def test_exception_marks_failed_and_reraises(store):
    """MLflow's lifecycle: an exception FAILED, a signal (Ctrl-C, SIGTERM) KILLED."""
    from mlflow.tracking import MlflowClient

    from cps_bench.records.faults import Interrupted

    uri, _ = store
    with pytest.raises(RuntimeError, match="boom"), Tracker(uri, "exp-a", "bad") as tr:
        tr.log_metrics({"x": 1.0})
        raise RuntimeError("boom")
    assert _status(uri, tr.run_id) == "FAILED"
    with pytest.raises(KeyboardInterrupt), Tracker(uri, "exp-a", "ctrl-c") as tr2:
        raise KeyboardInterrupt
    assert _status(uri, tr2.run_id) == "KILLED"
    with pytest.raises(Interrupted), Tracker(uri, "exp-a", "sigterm") as tr5:
        raise Interrupted(15)
    assert _status(uri, tr5.run_id) == "KILLED"
    tags = MlflowClient(uri).get_run(tr5.run_id).data.tags
    assert tags[tracking.KILLED_REASON_TAG] == "interrupted by SIGTERM"
    with pytest.raises(SystemExit), Tracker(uri, "exp-a", "exit1") as tr3:
        raise SystemExit(1)
    assert _status(uri, tr3.run_id) == "FAILED"
    with pytest.raises(SystemExit), Tracker(uri, "exp-a", "exit0") as tr4:
        raise SystemExit(0)
    assert _status(uri, tr4.run_id) == "FINISHED"


def test_nested_run_and_parent_helpers(store):
    uri, _ = store
    parent = tracking.start_parent(uri, "exp-sweep", "sweep", params={"sweep": {"n": 2}})
    assert _status(uri, parent) == "RUNNING"
    children = []
    for i in range(2):
        with Tracker(uri, "exp-sweep", f"child{i}", parent_run_id=parent) as tr:
            tr.log_metrics({"m": float(i)})
            children.append(tr.run_id)
    tracking.end_run(uri, parent, "FINISHED")
    c = MlflowClient(uri)
    assert c.get_run(parent).info.status == "FINISHED"
    assert c.get_run(parent).data.params == {"sweep.n": "2"}
    for cid in children:
        run = c.get_run(cid)
        assert run.data.tags[tracking.PARENT_RUN_TAG] == parent
        assert run.info.status == "FINISHED"
    exp_id = c.get_experiment_by_name("exp-sweep").experiment_id
    found = c.search_runs([exp_id], filter_string=f"tags.mlflow.parentRunId = '{parent}'")
    assert {r.info.run_id for r in found} == set(children)
    with pytest.raises(ValueError):
        tracking.end_run(uri, parent, "DONE")
    with pytest.raises(mlflow.exceptions.MlflowException):
        Tracker(uri, "exp-sweep", "orphan", parent_run_id="0" * 32).__enter__()


def test_metric_series_2500_points(store):
    uri, _ = store
    curve = [(k, 0.5 * k) for k in range(2500)]
    with Tracker(uri, "exp-a", "curves") as tr:
        tr.log_metric_series({"train/reward": curve, "train/short": [(0, 1.0), (1, 2.0)]})
    c = MlflowClient(uri)
    hist = c.get_metric_history(tr.run_id, "train/reward")
    assert len(hist) == 2500
    assert sorted((m.step, m.value) for m in hist) == curve
    assert len(c.get_metric_history(tr.run_id, "train/short")) == 2


def test_disabled_creates_nothing(tmp_path):
    uri = f"sqlite:///{tmp_path}/nothing/mlflow.db"
    with Tracker(uri, "exp", "r", params={"a": 1}, enabled=False) as tr:
        tr.log_metrics({"x": 1.0})
        tr.log_metric_series({"y": [(0, 1.0)]})
        tr.log_artifact(tmp_path / "missing.txt")
        tr.log_artifacts(tmp_path)
        tr.set_tags({"t": 1})
        assert tr.run_id is None and not tr.active
    assert tr.overhead_s == 0.0
    assert not (tmp_path / "nothing").exists()
    assert list(tmp_path.iterdir()) == []


def test_log_to_run(store, tmp_path):
    uri, _ = store
    parent = tracking.start_parent(uri, "exp-sweep", "sweep-report")
    (tmp_path / "rep").mkdir()
    (tmp_path / "rep" / "kpis.md").write_text("# report")
    tracking.log_to_run(
        uri,
        parent,
        metrics={"report/n_jobs": 3},
        tags={"report.best_error": "pid/ddpg/pro"},
        artifacts_dir=tmp_path / "rep",
        artifact_path="report",
    )
    tracking.log_to_run(uri, parent)  # nothing to log: a no-op
    c = MlflowClient(uri)
    run = c.get_run(parent)
    assert run.info.status == "RUNNING"  # untouched
    assert run.data.metrics == {"report/n_jobs": 3.0}
    assert run.data.tags["report.best_error"] == "pid/ddpg/pro"
    assert [a.path for a in c.list_artifacts(parent, "report")] == ["report/kpis.md"]
    tracking.end_run(uri, parent)
    with pytest.raises(mlflow.exceptions.MlflowException):
        tracking.log_to_run(uri, "0" * 32, metrics={"x": 1.0})


def test_end_orphans(store):
    uri, _ = store
    from cps_bench.records import jobs

    me = jobs.process_identity()
    dead = {**me, "pid": "999999", "pid_started": "1.0"}
    parent = tracking.start_parent(uri, "exp-orphans", "sweep", tags=me)
    live = tracking.Tracker(uri, "exp-orphans", "live", tags=me, parent_run_id=parent).__enter__()
    gone = tracking.Tracker(uri, "exp-orphans", "gone", tags=dead, parent_run_id=parent).__enter__()
    other = tracking.Tracker(uri, "exp-orphans", "remote", tags={**dead, "host": "elsewhere"})
    other.__enter__()
    ended = tracking.end_orphans(uri, "exp-orphans")
    assert [name for name, _ in ended] == ["gone"]
    assert "pid 999999" in ended[0][1]
    from mlflow.tracking import MlflowClient

    client = MlflowClient(uri)
    assert client.get_run(gone.run_id).info.status == "KILLED"
    assert "is gone" in client.get_run(gone.run_id).data.tags[tracking.KILLED_REASON_TAG]
    assert client.get_run(live.run_id).info.status == "RUNNING"
    assert client.get_run(other.run_id).info.status == "RUNNING"  # another host: unknown
    ended = tracking.end_orphans(uri, "exp-orphans", parent)  # the sweep is over: its children go
    assert [name for name, _ in ended] == ["live"]
    assert client.get_run(parent).info.status == "RUNNING"  # the parent is ended by its sweep
    assert client.get_run(other.run_id).info.status == "RUNNING"
