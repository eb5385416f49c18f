"""MLflow tracking: the only module of the package that imports ``mlflow``.

Everything goes through :class:`mlflow.tracking.MlflowClient` with an explicit tracking URI, so
no global MLflow state (tracking URI, active-run stack) is touched and several trackers can be
used one after the other in one process. ``mlflow`` is imported lazily: ``flatten``,
``default_uri`` and disabled trackers work without paying its import time.

Artifact locations: with a sqlite backend MLflow's default artifact root is ``./mlartifacts``
relative to the working directory, so experiments created here get
``<folder of the .db file>/artifacts/<experiment name>`` instead (``<repo>/mlruns/artifacts/...``
for :func:`default_uri`). For http(s) and other URIs the server decides.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import time
import urllib.parse
import urllib.request
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from mlflow.tracking import MlflowClient

log = logging.getLogger(__name__)

REPO_ROOT = Path(__file__).resolve().parents[2]
"""Project root: the parent folder of the ``cps_bench`` package."""

# Limits of mlflow.utils.validation (checked against MLflow in tests/records/test_tracking.py).
MAX_PARAM_VAL_LENGTH = 6000
MAX_TAG_VAL_LENGTH = 8000
MAX_KEY_LENGTH = 250
MAX_PARAMS_PER_BATCH = 100
MAX_METRICS_PER_BATCH = 1000

PARENT_RUN_TAG = "mlflow.parentRunId"
_STATUSES = ("FINISHED", "FAILED", "KILLED")
_BAD_KEY_CHARS = re.compile(r"[^\w./\- :]")


# --------------------------------------------------------------------------- store & URIs


def default_uri() -> str:
    """Tracking URI of the project store, ``sqlite:///<repo>/mlruns/mlflow.db``.

    Creates ``<repo>/mlruns`` if needed.
    """
    root = REPO_ROOT / "mlruns"
    root.mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{root / 'mlflow.db'}"


def _sqlite_path(uri: str) -> Path | None:
    """Database file of a ``sqlite:///`` URI (absolute), else None."""
    if not uri.startswith("sqlite:"):
        return None
    from sqlalchemy.engine import make_url

    db = make_url(uri).database
    if not db or db == ":memory:":
        return None
    return Path(db).expanduser().resolve()


def artifact_root(uri: str) -> Path | None:
    """Folder holding the artifacts of experiments created by this module for ``uri``.

    Args:
        uri: tracking URI.

    Returns:
        ``<folder of the db>/artifacts`` for a sqlite URI, None (server decides) otherwise.
    """
    db = _sqlite_path(uri)
    return None if db is None else db.parent / "artifacts"


def _resolve_uri(uri: str | None) -> str:
    uri = default_uri() if uri is None else str(uri)
    db = _sqlite_path(uri)
    if db is not None:
        db.parent.mkdir(parents=True, exist_ok=True)
    return uri


# MLflow's HTTP client retries 7 times with exponential backoff (minutes against a dead
# server); a job rather notes what it could not log and goes on (see Tracker).
_HTTP_DEFAULTS = {
    "MLFLOW_HTTP_REQUEST_MAX_RETRIES": "2",
    "MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR": "1",
    "MLFLOW_HTTP_REQUEST_TIMEOUT": "30",
}


LOCK_SUFFIX = ".lock"
_READY: set[str] = set()  # sqlite URIs whose store this process has created or opened


@contextlib.contextmanager
def store_lock(db: Path) -> Iterator[None]:
    """An exclusive ``fcntl.flock`` on ``<db>.lock`` (created next to the database, kept).

    MLflow creates a fresh sqlite store's tables and runs its migrations in whichever
    process opens it first; two processes doing so at once crash (alembic's "Online
    migration expected to match one row"). Held while a process opens a store for the
    first time, it makes the others wait until the tables exist and are migrated.
    """
    import fcntl

    db.parent.mkdir(parents=True, exist_ok=True)
    with open(db.with_name(db.name + LOCK_SUFFIX), "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _client(uri: str) -> MlflowClient:
    """A client of ``uri``; the first one of a sqlite store in this process opens (creates,
    migrates) the store under :func:`store_lock`."""
    from mlflow.tracking import MlflowClient

    for key, value in _HTTP_DEFAULTS.items():
        os.environ.setdefault(key, value)
    db = _sqlite_path(uri)
    if db is None or uri in _READY:
        return MlflowClient(tracking_uri=uri)
    store_log = logging.getLogger("mlflow.store.db.utils")  # "Creating initial ... tables"
    level = store_log.level
    with store_lock(db):
        store_log.setLevel(logging.WARNING)
        try:
            client = MlflowClient(tracking_uri=uri)  # opens the store: tables, migrations
        finally:
            store_log.setLevel(level)
        _READY.add(uri)
    return client


def is_outage(exc: BaseException) -> bool:
    """Whether ``exc`` says the tracking server could not be reached (not a bad request)."""
    if isinstance(exc, ConnectionError | TimeoutError):
        return True
    text = f"{type(exc).__name__}: {exc}"
    return any(
        s in text
        for s in ("Max retries exceeded", "Connection refused", "failed with exception",
                  "ConnectionError", "RemoteDisconnected", "Read timed out")
    )  # fmt: skip


def init_store(uri: str | None) -> None:
    """Create the tracking store (run MLflow's DB migrations) in the calling process.

    Idempotent; safe in several processes at once (:func:`store_lock`). A sweep calls it
    before starting its jobs.

    Args:
        uri: tracking URI (None: :func:`default_uri`).
    """
    _client(_resolve_uri(uri)).search_experiments(max_results=1)


SCHEMES = ("sqlite", "http", "https", "file")
REACH_TIMEOUT_S = 3.0


def _first_existing(path: Path) -> Path:
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def _check_path(path: Path) -> str | None:
    """Why ``path`` (a file or folder to be created) cannot be written, or None."""
    import tempfile

    if path.exists():
        return None if os.access(path, os.W_OK) else f"{path} is not writable"
    base = _first_existing(path.parent)
    if not base.is_dir():
        return f"{base} is not a folder"
    try:  # a real write: permissions alone miss read-only and pseudo file systems
        with tempfile.TemporaryFile(dir=base):
            pass
    except OSError as exc:
        return f"{base} is not writable ({exc.strerror})"
    return None


def check_uri(uri: str, timeout_s: float = REACH_TIMEOUT_S) -> str | None:
    """Why the store at ``uri`` cannot be used (scheme, writable path, server reachable), or None.

    Fast (a file check, or one HTTP request of at most ``timeout_s``): run it before any work.
    """
    uri = uri or default_uri()
    scheme = urllib.parse.urlparse(uri).scheme
    if scheme not in SCHEMES:
        return (
            f"the scheme must be sqlite:///<file>, http(s)://<host>:<port> or file:///<folder> "
            f"(empty: {default_uri()})"
        )
    if scheme == "sqlite":
        db = _sqlite_path(uri)
        return None if db is None else _check_path(db)
    if scheme == "file":
        return _check_path(Path(urllib.parse.urlparse(uri).path))
    url = uri.rstrip("/") + "/health"
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    try:
        with opener.open(url, timeout=timeout_s) as resp:
            if resp.status == 200:
                return None
            return f"{url} answered HTTP {resp.status}, not an MLflow server"
    except (TimeoutError, OSError) as exc:
        reason = getattr(exc, "reason", exc)
        return f"no MLflow server answers at {uri} within {timeout_s:g} s ({reason})"


def find_finished(uri: str, experiment: str, parent: str, chash: str) -> dict | None:
    """A FINISHED run under ``parent`` with configuration hash ``chash``: ``{run_id, mse}``."""
    client = _client(_resolve_uri(uri))
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return None
    runs = client.search_runs(
        [exp.experiment_id],
        filter_string=f"tags.{PARENT_RUN_TAG} = '{parent}' and tags.config_hash = '{chash}' "
        "and attributes.status = 'FINISHED'",
        max_results=1,
    )
    if not runs:
        return None
    mse = runs[0].data.metrics.get("kpi/all/mse", float("nan"))
    return {"run_id": runs[0].info.run_id, "mse": mse}


KILLED_REASON_TAG = "cps_bench.killed_reason"


def end_orphans(uri: str, experiment: str, parent: str | None = None) -> list[tuple[str, str]]:
    """End as KILLED the runs still RUNNING whose process is gone; ``[(run name, reason)]``.

    A run is an orphan when its process (tags ``host``, ``pid``) is gone from this host, or,
    with ``parent``, when it is a child of that (ended) sweep, wherever it ran. Each gets the
    tag ``cps_bench.killed_reason``.
    """
    from cps_bench.records.monitor import process_alive

    client = _client(_resolve_uri(uri))
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return []
    running = client.search_runs([exp.experiment_id], "attributes.status = 'RUNNING'")
    ended = []
    for run in running:
        tags = run.data.tags
        where = f"host {tags.get('host', '?')}, pid {tags.get('pid', '?')}"
        alive = process_alive(tags.get("host"), tags.get("pid"), tags.get("pid_started"))
        if parent is not None and tags.get(PARENT_RUN_TAG) == parent and run.info.run_id != parent:
            reason = f"its sweep ended while it was RUNNING: its job process ({where}) died"
        elif alive is False and "pid" in tags:
            reason = f"its process ({where}) is gone: killed (SIGKILL, out of memory, node lost)"
        else:
            continue
        _log_tags(client, run.info.run_id, {KILLED_REASON_TAG: reason})
        client.set_terminated(run.info.run_id, "KILLED")
        ended.append((run.info.run_name, reason))
    return ended


def run_status(uri: str, run_id: str) -> str | None:
    """The status of run ``run_id`` (``RUNNING``, ``FINISHED``, ...); None if it is gone."""
    from mlflow.exceptions import MlflowException

    try:
        run = _client(_resolve_uri(uri)).get_run(run_id)
    except MlflowException:
        return None
    return None if run.info.lifecycle_stage == "deleted" else run.info.status


def finished_run(uri: str, run_id: str) -> dict | None:
    """``{"metrics": {...}, "params": {...}}`` of run ``run_id`` when it is FINISHED, else
    None (gone, deleted, or another status)."""
    from mlflow.exceptions import MlflowException

    try:
        run = _client(_resolve_uri(uri)).get_run(run_id)
    except MlflowException:
        return None
    if run.info.lifecycle_stage == "deleted" or run.info.status != "FINISHED":
        return None
    return {"metrics": dict(run.data.metrics), "params": dict(run.data.params)}


def download_artifact(uri: str, run_id: str, path: str, dst: Path) -> Path | None:
    """Copy artifact ``path`` of run ``run_id`` into folder ``dst``; its local path, or None
    when the run has no such artifact."""
    from mlflow.exceptions import MlflowException

    try:
        local = _client(_resolve_uri(uri)).download_artifacts(run_id, path, str(dst))
    except (MlflowException, OSError):
        return None
    return Path(local) if Path(local).is_file() else None


def end_orphan(uri: str, run_id: str, reason: str) -> bool:
    """End run ``run_id`` as KILLED, tagged with ``reason``, if it is still RUNNING; True if
    it was (a single run's job dir found RUNNING by a dead process)."""
    if run_status(uri, run_id) != "RUNNING":
        return False
    client = _client(_resolve_uri(uri))
    _log_tags(client, run_id, {KILLED_REASON_TAG: reason})
    client.set_terminated(run_id, "KILLED")
    return True


def reopen_run(uri: str, run_id: str) -> bool:
    """Set an existing run RUNNING again (a resumed sweep's parent); False if it is gone.

    The run's ``host``/``pid`` tags become the calling process's (it owns the run now).
    """
    from mlflow.exceptions import MlflowException

    from cps_bench.records.monitor import process_identity

    client = _client(_resolve_uri(uri))
    try:
        run = client.get_run(run_id)
    except MlflowException:
        return False
    if run.info.lifecycle_stage == "deleted":
        return False
    _log_tags(client, run_id, process_identity())
    if KILLED_REASON_TAG in run.data.tags:
        client.delete_tag(run_id, KILLED_REASON_TAG)
    client.update_run(run_id, status="RUNNING")
    return True


def experiment_id(uri: str, experiment: str, tags: Mapping[str, str] | None = None) -> str:
    """Get or create ``experiment``; set its ``tags`` (e.g. the UI's experiment kind)."""
    uri = _resolve_uri(uri)
    client = _client(uri)
    exp_id = _experiment_id(client, uri, experiment)
    for k, v in (tags or {}).items():
        client.set_experiment_tag(exp_id, k, v)
    return exp_id


def _experiment_id(client: MlflowClient, uri: str, name: str) -> str:
    """Get or create experiment ``name`` (safe against a concurrent create)."""
    from mlflow.exceptions import MlflowException

    exp = client.get_experiment_by_name(name)
    if exp is None:
        root = artifact_root(uri)
        location = None
        if root is not None:
            safe = re.sub(r"[^\w.\-]+", "_", name).strip("._") or "experiment"
            location = (root / safe).as_uri()
        try:
            return client.create_experiment(name, artifact_location=location)
        except MlflowException:  # created meanwhile by another process
            exp = client.get_experiment_by_name(name)
            if exp is None:
                raise
    if exp.lifecycle_stage == "deleted":
        log.warning("restoring deleted MLflow experiment %r", name)
        client.restore_experiment(exp.experiment_id)
    return exp.experiment_id


# --------------------------------------------------------------------------- params & keys


def sanitize_key(key: str) -> str:
    """Make ``key`` a valid MLflow param/metric/tag name.

    Valid characters (alphanumerics, ``_ - . / :`` and space) are kept, so ``kpi/<scenario>/<key>``
    and ``train/<name>`` pass unchanged; others become ``_``. Empty path segments and a
    leading ``/`` are removed; keys are cut to 250 characters.

    Args:
        key: raw name.
    """
    k = _BAD_KEY_CHARS.sub("_", str(key))
    if "/" in k or k in (".", ".."):
        parts = [p for p in k.split("/") if p not in ("", ".")]
        k = "/".join("__" if p == ".." else p for p in parts)
    return k[:MAX_KEY_LENGTH] or "_"


def flatten(cfg: Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    """Flatten a nested config into ``{"a.b.c": "value"}`` with string values.

    Mappings (dicts, OmegaConf DictConfig) are recursed into; everything else, lists
    included, becomes ``str(value)`` cut to MLflow's param value limit (6000 characters).
    An empty mapping gives ``"{}"``.

    Args:
        cfg: nested mapping.
        prefix: key prefix (without the trailing dot).
    """
    if not isinstance(cfg, Mapping):
        raise TypeError(f"flatten expects a mapping, got {type(cfg).__name__}")
    out: dict[str, str] = {}
    for k, v in cfg.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, Mapping):
            if len(v):
                out.update(flatten(v, key))
            else:
                out[key] = "{}"
        else:
            if not isinstance(v, str | int | float | bool | type(None)):
                with contextlib.suppress(Exception):  # OmegaConf ListConfig -> plain list
                    from omegaconf import OmegaConf

                    if OmegaConf.is_config(v):
                        v = OmegaConf.to_container(v, resolve=True)
            out[key] = str(v)[:MAX_PARAM_VAL_LENGTH]
    return out


def _chunks(items: list[Any], size: int) -> Iterator[list[Any]]:
    for i in range(0, len(items), size):
        yield items[i : i + size]


def _now_ms() -> int:
    return int(time.time() * 1000)


def _log_params(client: MlflowClient, run_id: str, params: Mapping[str, Any]) -> None:
    from mlflow.entities import Param

    flat = flatten(params)
    objs = [Param(sanitize_key(k), v) for k, v in flat.items()]
    for chunk in _chunks(objs, MAX_PARAMS_PER_BATCH):
        client.log_batch(run_id, params=chunk)


def _log_tags(client: MlflowClient, run_id: str, tags: Mapping[str, Any]) -> None:
    from mlflow.entities import RunTag

    objs = [RunTag(sanitize_key(k), str(v)[:MAX_TAG_VAL_LENGTH]) for k, v in tags.items()]
    for chunk in _chunks(objs, MAX_PARAMS_PER_BATCH):
        client.log_batch(run_id, tags=chunk)


def _create_run(
    client: MlflowClient,
    uri: str,
    experiment: str,
    run_name: str,
    params: Mapping[str, Any] | None,
    tags: Mapping[str, Any] | None,
    parent_run_id: str | None,
) -> str:
    from mlflow.tracking.context.registry import resolve_tags

    exp_id = _experiment_id(client, uri, experiment)
    user_tags = {sanitize_key(k): str(v)[:MAX_TAG_VAL_LENGTH] for k, v in (tags or {}).items()}
    if parent_run_id is not None:
        parent = client.get_run(parent_run_id)  # raises if it does not exist
        if parent.info.lifecycle_stage == "deleted":
            raise ValueError(f"parent run {parent_run_id} is deleted")
        user_tags[PARENT_RUN_TAG] = parent_run_id
    try:  # user, source name/type, git commit: like mlflow.start_run
        all_tags = resolve_tags(user_tags)
    except Exception:  # pragma: no cover - context providers are best effort
        all_tags = user_tags
    run = client.create_run(exp_id, tags=all_tags, run_name=run_name)
    run_id = run.info.run_id
    try:
        if params:
            _log_params(client, run_id, params)
    except BaseException:
        client.set_terminated(run_id, "FAILED")
        raise
    return run_id


def start_parent(
    uri: str | None,
    experiment: str,
    run_name: str,
    params: Mapping[str, Any] | None = None,
    tags: Mapping[str, Any] | None = None,
) -> str:
    """Create a (sweep) parent run and leave it RUNNING; close it with :func:`end_run`.

    Args:
        uri: tracking URI (None: :func:`default_uri`).
        experiment: experiment name (created if missing).
        run_name: name of the parent run.
        params: nested params, flattened with :func:`flatten`.
        tags: run tags.

    Returns:
        The run id, to pass as ``parent_run_id`` to child :class:`Tracker` s.
    """
    uri = _resolve_uri(uri)
    return _create_run(_client(uri), uri, experiment, run_name, params, tags, None)


def end_run(uri: str | None, run_id: str, status: str = "FINISHED") -> None:
    """Terminate run ``run_id`` with ``status``.

    Args:
        uri: tracking URI (None: :func:`default_uri`).
        run_id: run to end.
        status: ``"FINISHED"``, ``"FAILED"`` or ``"KILLED"``.
    """
    if status not in _STATUSES:
        raise ValueError(f"status must be one of {_STATUSES}, got {status!r}")
    _client(_resolve_uri(uri)).set_terminated(run_id, status)


def log_to_run(
    uri: str | None,
    run_id: str,
    *,
    metrics: Mapping[str, float] | None = None,
    tags: Mapping[str, Any] | None = None,
    artifacts_dir: str | Path | None = None,
    artifact_path: str | None = None,
    step: int = 0,
) -> None:
    """Log metrics (at ``step``), tags and a folder of artifacts to an existing run.

    Used e.g. to attach a sweep report to the sweep's parent run; the run's status is not touched.

    Args:
        uri: tracking URI (None: :func:`default_uri`).
        run_id: an existing run (raises if it does not exist).
        metrics: ``{name: value}``; values are converted with ``float``.
        tags: ``{name: value}`` (values as strings, cut to 8000 characters).
        artifacts_dir: local folder whose content is copied into the run's artifacts.
        artifact_path: sub-folder inside the run's artifact root.
    """
    from mlflow.entities import Metric

    client = _client(_resolve_uri(uri))
    client.get_run(run_id)  # raises MlflowException for an unknown run
    if metrics:
        ts = _now_ms()
        objs = [Metric(sanitize_key(k), float(v), ts, int(step)) for k, v in metrics.items()]
        for chunk in _chunks(objs, MAX_METRICS_PER_BATCH):
            client.log_batch(run_id, metrics=chunk)
    if tags:
        _log_tags(client, run_id, tags)
    if artifacts_dir is not None:
        client.log_artifacts(run_id, str(artifacts_dir), artifact_path)


# --------------------------------------------------------------------------- Tracker


class Tracker:
    """One MLflow run as a context manager.

    The run is created on ``__enter__`` (experiment created if missing, params flattened and
    logged in batches) and ended on ``__exit__``, as MLflow's own run lifecycle does:
    FINISHED, KILLED when the process is interrupted (``KeyboardInterrupt``, a signal's
    :class:`cps_bench.records.faults.Interrupted`), FAILED when another exception propagates
    (``SystemExit`` with a non-zero code included). With ``resume_run_id`` the run of that
    id is continued instead (set RUNNING again, its params kept; its metric histories go
    on). With ``enabled=False`` nothing is created and every method is a no-op.

    Args:
        uri: tracking URI (None: :func:`default_uri`).
        experiment: experiment name.
        run_name: run name.
        params: nested params, flattened with :func:`flatten`.
        tags: run tags.
        parent_run_id: make this a nested run of that run (tag ``mlflow.parentRunId``, which is
            what ``mlflow.start_run(nested=True, parent_run_id=...)`` sets).
        enabled: False for a no-op tracker.
        resume_run_id: continue this existing run (a resumed job); ``tags`` are set on it.

    Attributes:
        overhead_s: total wall time spent in tracking calls (enter/exit included; the one-off
            ``import mlflow`` is excluded and reported as ``import_s``).
        import_s: time the first ``__enter__`` spent importing mlflow (~0 once imported).
        status: final run status after exit (None before).
        not_logged: what could not be logged because the tracking server went away (the
            tracker then stops calling it; the job goes on, ``cps_bench.runner.sync`` logs it later).
    """

    def __init__(
        self,
        uri: str | None,
        experiment: str,
        run_name: str,
        *,
        params: Mapping[str, Any] | None = None,
        tags: Mapping[str, Any] | None = None,
        parent_run_id: str | None = None,
        enabled: bool = True,
        resume_run_id: str | None = None,
    ) -> None:
        self.uri = uri
        self.experiment = experiment
        self.run_name = run_name
        self.params = dict(params or {})
        self.tags = dict(tags or {})
        self.parent_run_id = parent_run_id
        self.enabled = bool(enabled)
        self.resume_run_id = resume_run_id
        self.resumed = False
        self.overhead_s = 0.0
        self.import_s = 0.0
        self.status: str | None = None
        self.not_logged: list[str] = []
        self._client: MlflowClient | None = None
        self._run_id: str | None = None
        self._entered = False
        self._lost = False

    # ------------------------------------------------------------------ helpers
    @contextlib.contextmanager
    def _timed(self) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.overhead_s += time.perf_counter() - t0

    @property
    def active(self) -> bool:
        """True between a successful ``__enter__`` and ``__exit__`` of an enabled tracker."""
        return self.enabled and self._run_id is not None and self.status is None

    def _call(self, what: str, fn, *args: Any) -> None:
        """``fn(*args)`` against the store; on an outage note ``what`` and stop calling it."""
        if not (self.enabled and self._entered and self.status is None):
            return
        if self._lost or self._run_id is None:
            self.not_logged.append(what)
            return
        with self._timed():
            try:
                fn(*args)
            except Exception as exc:
                if not is_outage(exc):
                    raise
                self._lost = True
                self.not_logged.append(what)
                log.warning("tracking store %s unreachable (%s): logging stops", self.uri, exc)

    @property
    def run_id(self) -> str | None:
        """Run id (None when disabled or not started)."""
        return self._run_id

    @property
    def artifact_uri(self) -> str | None:
        """Artifact URI of the run (None when disabled or not started)."""
        if not self.active:
            return None
        with self._timed():
            return self._client.get_run(self._run_id).info.artifact_uri

    # ------------------------------------------------------------------ context manager
    def __enter__(self) -> Tracker:
        if not self.enabled:
            return self
        if self._run_id is not None:
            raise RuntimeError("a Tracker can only be entered once")
        t0 = time.perf_counter()
        import mlflow.tracking  # noqa: F401  (one-off per process; kept out of overhead_s)

        self.import_s = time.perf_counter() - t0
        self._entered = True
        with self._timed():
            self.uri = _resolve_uri(self.uri)
            self._client = _client(self.uri)
            try:
                if self.resume_run_id is not None and reopen_run(self.uri, self.resume_run_id):
                    self._run_id, self.resumed = self.resume_run_id, True
                    _log_tags(self._client, self._run_id, self.tags)
                else:
                    self._run_id = _create_run(
                        self._client,
                        self.uri,
                        self.experiment,
                        self.run_name,
                        self.params,
                        self.tags,
                        self.parent_run_id,
                    )
            except Exception as exc:
                if not is_outage(exc):
                    raise
                self._lost = True
                self.not_logged.append("the run (params, tags)")
                log.warning("tracking store %s unreachable (%s): no run", self.uri, exc)
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self.enabled and self._entered and self._run_id is None and self.status is None:
            self.status = "FAILED" if exc_type is not None else "FINISHED"
            return
        if not self.active:
            return
        from cps_bench.records.faults import is_interrupt, signal_name

        failed = exc_type is not None
        if isinstance(exc, SystemExit) and exc.code in (None, 0):
            failed = False
        status = "FAILED" if failed else "FINISHED"
        if is_interrupt(exc):
            status = "KILLED"
        with self._timed():
            try:
                if status == "KILLED":
                    reason = f"interrupted by {signal_name(exc)}"
                    _log_tags(self._client, self._run_id, {KILLED_REASON_TAG: reason})
                self._client.set_terminated(self._run_id, status)
            except Exception as exc:
                if is_outage(exc):
                    self.not_logged.append(f"the run's end status {status}")
                elif not failed:
                    raise
                else:
                    log.exception("could not mark MLflow run %s as FAILED", self._run_id)
            finally:
                self.status = status

    # ------------------------------------------------------------------ logging
    def set_tags(self, tags: Mapping[str, Any]) -> None:
        """Set run tags (values as strings, cut to 8000 characters).

        Args:
            tags: ``{name: value}``.
        """
        if tags:
            self._call(f"tags {', '.join(tags)}", _log_tags, self._client, self._run_id, tags)

    def _log_metric_objs(self, items: Iterable[tuple[str, float, int]]) -> None:
        from mlflow.entities import Metric

        ts = _now_ms()
        objs = [Metric(sanitize_key(k), float(v), ts, int(s)) for k, v, s in items]
        for chunk in _chunks(objs, MAX_METRICS_PER_BATCH):
            self._client.log_batch(self._run_id, metrics=chunk)

    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        """Log scalar metrics in one batched call (chunked above 1000 metrics).

        Args:
            metrics: ``{name: value}``; values are converted with ``float``.
            step: step of all values (default 0).
        """
        if not metrics:
            return
        s = 0 if step is None else int(step)
        items = [(k, v, s) for k, v in metrics.items()]
        what = f"{len(items)} metrics ({next(iter(metrics))}, ...)"
        self._call(what, self._log_metric_objs, items)

    def log_metric_series(self, name_to_values: Mapping[str, Iterable[tuple[int, float]]]) -> None:
        """Log whole curves, in batches of <= 1000 points per call.

        Args:
            name_to_values: ``{name: [(step, value), ...]}``.
        """
        if not name_to_values:
            return
        items = [(k, v, s) for k, series in name_to_values.items() for s, v in series]
        self._call(f"curves {', '.join(name_to_values)}", self._log_metric_objs, items)

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None:
        """Copy a file into the run's artifacts.

        Args:
            path: local file.
            artifact_path: sub-folder inside the run's artifact root.
        """
        client = self._client
        self._call(
            f"artifact {Path(path).name}",
            lambda: client.log_artifact(self._run_id, str(path), artifact_path),
        )

    def log_artifacts(self, dir: str | Path, artifact_path: str | None = None) -> None:
        """Copy a folder's content into the run's artifacts.

        Args:
            dir: local folder.
            artifact_path: sub-folder inside the run's artifact root.
        """
        client = self._client
        self._call(
            f"artifacts {Path(dir).name}/",
            lambda: client.log_artifacts(self._run_id, str(dir), artifact_path),
        )
