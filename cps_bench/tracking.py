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
import re
import time
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from mlflow.tracking import MlflowClient

log = logging.getLogger(__name__)

REPO_ROOT = Path(__file__).resolve().parents[1]
"""Project root: the parent folder of the ``cps_bench`` package."""

# Limits of mlflow.utils.validation (checked against MLflow in tests/test_tracking.py).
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


def _client(uri: str) -> MlflowClient:
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri=uri)


def init_store(uri: str | None) -> None:
    """Create the tracking store (run MLflow's DB migrations) in the calling process.

    Call it once before starting parallel jobs: two processes migrating a fresh sqlite DB at the
    same time crash. Idempotent.

    Args:
        uri: tracking URI (None: :func:`default_uri`).
    """
    _client(_resolve_uri(uri)).search_experiments(max_results=1)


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
    uri: str | None, experiment: str, run_name: str, params: Mapping[str, Any] | None = None
) -> str:
    """Create a (sweep) parent run and leave it RUNNING; close it with :func:`end_run`.

    Args:
        uri: tracking URI (None: :func:`default_uri`).
        experiment: experiment name (created if missing).
        run_name: name of the parent run.
        params: nested params, flattened with :func:`flatten`.

    Returns:
        The run id, to pass as ``parent_run_id`` to child :class:`Tracker` s.
    """
    uri = _resolve_uri(uri)
    return _create_run(_client(uri), uri, experiment, run_name, params, None, None)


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
) -> None:
    """Log metrics (step 0), tags and a folder of artifacts to an existing run.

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
        objs = [Metric(sanitize_key(k), float(v), ts, 0) for k, v in metrics.items()]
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
    logged in batches) and ended on ``__exit__``: FINISHED, or FAILED when an exception
    propagates (``KeyboardInterrupt`` and ``SystemExit`` with a non-zero code included).
    With ``enabled=False`` nothing is created and every method is a no-op.

    Args:
        uri: tracking URI (None: :func:`default_uri`).
        experiment: experiment name.
        run_name: run name.
        params: nested params, flattened with :func:`flatten`.
        tags: run tags.
        parent_run_id: make this a nested run of that run (tag ``mlflow.parentRunId``, which is
            what ``mlflow.start_run(nested=True, parent_run_id=...)`` sets).
        enabled: False for a no-op tracker.

    Attributes:
        overhead_s: total wall time spent in tracking calls (enter/exit included; the one-off
            ``import mlflow`` is excluded and reported as ``import_s``).
        import_s: time the first ``__enter__`` spent importing mlflow (~0 once imported).
        status: final run status after exit (None before).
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
    ) -> None:
        self.uri = uri
        self.experiment = experiment
        self.run_name = run_name
        self.params = dict(params or {})
        self.tags = dict(tags or {})
        self.parent_run_id = parent_run_id
        self.enabled = bool(enabled)
        self.overhead_s = 0.0
        self.import_s = 0.0
        self.status: str | None = None
        self._client: MlflowClient | None = None
        self._run_id: str | None = None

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
        with self._timed():
            self.uri = _resolve_uri(self.uri)
            self._client = _client(self.uri)
            self._run_id = _create_run(
                self._client,
                self.uri,
                self.experiment,
                self.run_name,
                self.params,
                self.tags,
                self.parent_run_id,
            )
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if not self.active:
            return
        failed = exc_type is not None
        if isinstance(exc, SystemExit) and exc.code in (None, 0):
            failed = False
        status = "FAILED" if failed else "FINISHED"
        with self._timed():
            try:
                self._client.set_terminated(self._run_id, status)
            except Exception:
                if not failed:
                    raise
                log.exception("could not mark MLflow run %s as FAILED", self._run_id)
            finally:
                self.status = status

    # ------------------------------------------------------------------ logging
    def log_params(self, params: Mapping[str, Any]) -> None:
        """Log more (nested) params, flattened, in batches of <= 100.

        Args:
            params: nested mapping.
        """
        if not self.active:
            return
        with self._timed():
            _log_params(self._client, self._run_id, params)

    def set_tags(self, tags: Mapping[str, Any]) -> None:
        """Set run tags (values as strings, cut to 8000 characters).

        Args:
            tags: ``{name: value}``.
        """
        if not self.active or not tags:
            return
        with self._timed():
            _log_tags(self._client, self._run_id, tags)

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
        if not self.active or not metrics:
            return
        s = 0 if step is None else int(step)
        with self._timed():
            self._log_metric_objs((k, v, s) for k, v in metrics.items())

    def log_metric_series(self, name_to_values: Mapping[str, Iterable[tuple[int, float]]]) -> None:
        """Log whole curves, in batches of <= 1000 points per call.

        Args:
            name_to_values: ``{name: [(step, value), ...]}``.
        """
        if not self.active or not name_to_values:
            return
        with self._timed():
            self._log_metric_objs(
                (k, v, s) for k, series in name_to_values.items() for s, v in series
            )

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None:
        """Copy a file into the run's artifacts.

        Args:
            path: local file.
            artifact_path: sub-folder inside the run's artifact root.
        """
        if not self.active:
            return
        with self._timed():
            self._client.log_artifact(self._run_id, str(path), artifact_path)

    def log_artifacts(self, dir: str | Path, artifact_path: str | None = None) -> None:
        """Copy a folder's content into the run's artifacts.

        Args:
            dir: local folder.
            artifact_path: sub-folder inside the run's artifact root.
        """
        if not self.active:
            return
        with self._timed():
            self._client.log_artifacts(self._run_id, str(dir), artifact_path)
