"""Faults end in one line: signals raised as exceptions, storage errors told apart, what a
job kept listed.

* :class:`Interrupted` — SIGINT or SIGTERM while a command runs (:func:`signals_raise`):
  the job and its MLflow run end KILLED (MLflow's status for a run stopped from outside),
  a ``KeyboardInterrupt`` alike. A second signal during the clean-up is ignored, a third
  ends the process at once.
* :func:`storage_error` — the ``OSError`` of a full, read-only or failing disk anywhere in
  an exception's chain (MLflow and torch wrap it).
* :class:`Fault` — a job stopped by a fault; its message is the one line the user reads.
* :func:`kept` — the files a stopped job leaves, the precious ones first.
"""

from __future__ import annotations

import contextlib
import errno
import signal
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

from cps_bench.records.atomic import STORAGE_ERRNOS, WriteError, is_temp

EXIT_FAULT = 2
"""Exit status of a command stopped by bad input or a fault (a full disk, a signal)."""


class Interrupted(BaseException):
    """The process received ``signum`` (SIGINT, SIGTERM): stop, clean up, end KILLED."""

    def __init__(self, signum: int):
        self.signum = int(signum)
        super().__init__(self.signum)  # args: what pickling (a launcher's worker) passes back

    def __str__(self) -> str:
        return signal.Signals(self.signum).name


class Fault(Exception):
    """A job stopped by a fault (storage, unreadable input); ``str()`` is the one line."""


def is_interrupt(exc: BaseException | None) -> bool:
    """Whether ``exc`` stops the process from outside (a signal, Ctrl-C)."""
    return isinstance(exc, KeyboardInterrupt | Interrupted)


def signal_name(exc: BaseException | None) -> str:
    """``SIGINT`` for Ctrl-C, the signal's name for :class:`Interrupted`."""
    return signal.Signals(exc.signum).name if isinstance(exc, Interrupted) else "SIGINT"


_SIGNALS = (signal.SIGINT, signal.SIGTERM)
_RECEIVED = [0]  # signals received by this process (one interruption ends it)


def _handler(signum, frame) -> None:
    _RECEIVED[0] += 1
    if _RECEIVED[0] == 1:
        raise Interrupted(signum)
    if _RECEIVED[0] == 2:
        name = signal.Signals(signum).name
        print(f"warning: {name} again: cleaning up; once more ends at once", file=sys.stderr)
        return
    raise SystemExit(EXIT_FAULT)


@contextlib.contextmanager
def signals_raise() -> Iterator[None]:
    """While the block runs, SIGINT and SIGTERM raise :class:`Interrupted` (main thread only;
    elsewhere a no-op). The first signal raises; a second one, during the clean-up, is
    ignored; a third ends the process with status 2 (the count is the process's: blocks
    nest)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, _handler) for s in _SIGNALS}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def _chain(exc: BaseException | None) -> Iterator[BaseException]:
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        yield exc
        exc = exc.__cause__ or exc.__context__


_FULL_TEXT = ("database or disk is full", "No space left on device", "Disk quota exceeded")


def storage_error(exc: BaseException) -> OSError | None:
    """The storage ``OSError`` (full, quota, read-only, I/O) in ``exc``'s chain, or None.

    MLflow reports a full sqlite store as a ``MlflowException`` naming sqlite's "database or
    disk is full": that becomes an ``OSError(ENOSPC)`` too.
    """
    for e in _chain(exc):
        if isinstance(e, WriteError):
            return e
    for e in _chain(exc):
        if isinstance(e, OSError) and e.errno in STORAGE_ERRNOS:
            return e
    for e in _chain(exc):
        text = str(e)
        if any(t in text for t in _FULL_TEXT):
            return OSError(errno.ENOSPC, "No space left on device (the tracking store)")
    return None


def describe(err: OSError, job_dir: Path | None = None) -> str:
    """``no space left on device writing eval/trajectories.csv`` (relative to ``job_dir``)."""
    what = (err.strerror or str(err)).rstrip(".")
    what = what[0].lower() + what[1:] if what else "write failed"
    if not err.filename:
        return what
    path = Path(err.filename)
    if job_dir is not None and Path(job_dir) in path.parents:
        path = path.relative_to(job_dir)
    return f"{what} writing {path}"


_PRECIOUS = ("eval/kpis.csv", "eval/roc.csv", "policy.pt", "checkpoint.pt", "train/curves.csv")
_NOT_LISTED = {"job.json", "run.log", "error.txt", "timing.json", "checkpoint.prev.pt"}
GROUP_ABOVE = 3  # a folder of more files is listed as "plots/ (13 files)"


def kept(job_dir: Path) -> list[str]:
    """What a stopped job left in ``job_dir``: its files (relative), the precious ones first,
    a folder of many files as one entry; its state files, ``.hydra/`` and temporary files
    left out."""
    job_dir = Path(job_dir)
    if not job_dir.is_dir():
        return []
    files = sorted(
        p.relative_to(job_dir).as_posix()
        for p in job_dir.rglob("*")
        if p.is_file()
        and not is_temp(p)
        and ".hydra" not in p.relative_to(job_dir).parts
        and p.name not in _NOT_LISTED
        and not p.name.startswith(".")
        and not p.name.endswith(".summary.npz")
    )
    by_dir: dict[str, list[str]] = {}
    for f in files:
        by_dir.setdefault(f.rsplit("/", 1)[0] if "/" in f else "", []).append(f)
    out = []
    for d, names in by_dir.items():
        if d and len(names) > GROUP_ABOVE:
            out.append(f"{d}/ ({len(names)} files)")
        else:
            out += names
    rank = {name: i for i, name in enumerate(_PRECIOUS)}
    return sorted(out, key=lambda f: (rank.get(f, len(rank)), f))
