"""Atomic file writes: a temporary file next to the target, renamed onto it when complete.

A reader (the report, ``cps_bench.runner.sync``, a resumed job) sees either the old file or the
whole new one, never a file cut mid-row; a write that fails (a full disk, a kill) leaves
the target as it was and removes its temporary file, so the space it took is free again.
``os.replace`` is atomic on POSIX file systems; files are not ``fsync``-ed (a power loss
may lose the last writes, as with MLflow's own files).

Every writer of the package writes through :func:`replacing` (or the helpers on it);
checkpoints and policies too (:func:`cps_bench.agents.common.atomic_save`).
"""

from __future__ import annotations

import contextlib
import errno
import itertools
import os
from collections.abc import Iterator
from pathlib import Path
from typing import IO

TMP_SUFFIX = ".tmp"
_COUNTER = itertools.count()
STORAGE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EIO})
"""``errno`` values of a write that failed for want of storage (full, quota, read-only)."""


class WriteError(OSError):
    """A write that failed for want of storage; ``filename`` is the target (not the temp)."""


def temp_path(path: Path) -> Path:
    """The temporary file of ``path``: ``.<name>.<pid>.<n>.tmp`` in the same folder."""
    return path.with_name(f".{path.name}.{os.getpid()}.{next(_COUNTER)}{TMP_SUFFIX}")


def is_temp(path: Path) -> bool:
    """Whether ``path`` is a temporary file (left by a killed writer): ``*.tmp``."""
    return path.name.endswith(TMP_SUFFIX)


@contextlib.contextmanager
def replacing(path: Path | str, tmp: Path | None = None) -> Iterator[Path]:
    """Yield a temporary path to write ``path``'s new content to; rename it onto ``path``
    when the block ends, remove it when the block raises.

    ``tmp``: the temporary path (default :func:`temp_path`), for writers whose output
    depends on the file's name. An ``OSError`` of a full or read-only disk becomes a
    :class:`WriteError` naming ``path``; other errors pass unchanged.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path) if tmp is None else Path(tmp)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        storage = isinstance(exc, OSError) and exc.errno in STORAGE_ERRNOS
        if storage and not isinstance(exc, WriteError):
            raise WriteError(exc.errno, exc.strerror, str(path)) from exc
        raise


@contextlib.contextmanager
def open_atomic(path: Path | str, mode: str = "w", *, newline: str | None = None) -> Iterator[IO]:
    """``open(path, mode)`` on the temporary file of :func:`replacing` (closed before the
    rename: an error of the last flush keeps the old file); text is UTF-8."""
    encoding = None if "b" in mode else "utf-8"
    with replacing(path) as tmp, tmp.open(mode, newline=newline, encoding=encoding) as f:
        yield f


FULL_BELOW_BYTES = 1 << 20


def full_disk_error(path: Path | str) -> WriteError | None:
    """The :class:`WriteError` of a failed write to ``path`` whose writer did not say why
    (``torch.save`` raises a ``RuntimeError``), when ``path``'s disk has less than 1 MiB free;
    else None."""
    import shutil

    path = Path(path)
    try:
        free = shutil.disk_usage(path.parent).free
    except OSError:
        return None
    if free >= FULL_BELOW_BYTES:
        return None
    return WriteError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))


def write_text(path: Path | str, text: str) -> Path:
    """``path.write_text(text)``, atomically; returns ``path``."""
    with open_atomic(path, "w") as f:
        f.write(text)
    return Path(path)


def write_bytes(path: Path | str, data: bytes) -> Path:
    """``path.write_bytes(data)``, atomically; returns ``path``."""
    with open_atomic(path, "wb") as f:
        f.write(data)
    return Path(path)
