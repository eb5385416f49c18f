"""What a sweep's report reads of a job's ``eval/trajectories.csv``, written beside it.

The report needs of each ``trajectories.csv`` only the first episode of every scenario
(``t, r, y, attack``: the dynamic-response figure) and ``(n, Σ|e|, Σe²)`` over all rows
(the mean-|e| table), but parsing the file (62,400 rows a job in the paper study) was half
of the report's time. A job therefore writes those numbers, computed from the very values
it wrote as text, into ``eval/trajectories.summary.npz``, together with a digest of the
CSV's bytes; :func:`read` returns them only while the CSV still has those bytes (an edited,
re-written or truncated file is parsed again), so the report's numbers are the same with or
without the summary (``tests/evaluation/test_traj_summary.py``).

The file is a cache for the report: it is not logged to MLflow (``cps_bench.runner.sync`` leaves
it out too) and a job directory without it is read as before.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cps_bench.records import atomic

SUFFIX = ".summary.npz"
VERSION = 1

Trajectories = dict[str, dict[str, np.ndarray]]


def path_of(csv_path: Path) -> Path:
    """``eval/trajectories.summary.npz`` for ``eval/trajectories.csv``."""
    return csv_path.with_name(csv_path.stem + SUFFIX)


def digest(data: bytes) -> str:
    return hashlib.blake2b(data, digest_size=16).hexdigest()


def step_times(N: int, Ts: float) -> list[float]:
    """The ``t`` column of one episode: ``round(k Ts, 10)`` (the CSV holds their ``repr``)."""
    return [round(k * Ts, 10) for k in range(N)]


def write(csv_path: Path, scenarios: Sequence, Ts: float) -> Path | None:
    """The summary of ``csv_path``, just written from ``scenarios`` (``ScenarioResult``s).

    The values are the CSV's (float64 of the arrays: the text is their ``repr``); the sums
    run over the rows in the file's order, as the report's reader adds them. Returns
    ``None`` (and writes nothing) where the reader would not take the file as it is: a
    scenario twice, or a name the CSV quotes.
    """
    names = [res.scenario for res in scenarios]
    if len(set(names)) != len(names) or any(set(n) & set(',"\r\n') for n in names):
        path_of(csv_path).unlink(missing_ok=True)
        return None
    t, r, y, attack, lengths, e_parts = [], [], [], [], [], []
    for res in scenarios:
        a = res.arrays
        r_all, y_all = a["r"].astype(float), a["y"].astype(float)
        N = r_all.shape[1]
        t.append(np.array(step_times(N, Ts)))
        r.append(r_all[0])
        y.append(y_all[0])
        attack.append(a["attack"][0].astype(np.int64).astype(float))
        lengths.append(N)
        rr, yy = r_all.ravel(), y_all.ravel()
        ok = np.isfinite(rr) & np.isfinite(yy)
        e_parts.append(np.abs(rr[ok] - yy[ok]))
    e = np.concatenate(e_parts) if e_parts else np.zeros(0)
    sums = np.array([np.cumsum(e)[-1], np.cumsum(e * e)[-1]]) if e.size else np.full(2, math.nan)
    out = path_of(csv_path)
    with atomic.open_atomic(out, "wb") as f:
        np.savez(
            f,
            version=np.int64(VERSION),
            digest=np.str_(digest(csv_path.read_bytes())),
            scenarios=np.array(names, dtype=str),
            lengths=np.array(lengths, dtype=np.int64),
            t=_cat(t),
            r=_cat(r),
            y=_cat(y),
            attack=_cat(attack),
            n=np.int64(e.size),
            sums=sums,
        )
    return out


def _cat(parts: list[np.ndarray]) -> np.ndarray:
    return np.concatenate(parts) if parts else np.zeros(0)


def read(csv_path: Path) -> tuple[Trajectories, tuple | None] | None:
    """The report's ``(trajectories, (n, Σ|e|, Σe²))`` of ``csv_path`` from its summary;
    ``None`` when there is none, it is unreadable, of another version, or written for other
    bytes than the CSV's."""
    path = path_of(csv_path)
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            if int(z["version"]) != VERSION or str(z["digest"]) != digest(csv_path.read_bytes()):
                return None
            names, lengths = [str(s) for s in z["scenarios"]], z["lengths"]
            cols = {k: z[k] for k in ("t", "r", "y", "attack")}
            n, sums = int(z["n"]), z["sums"]
    except Exception:  # a damaged cache: parse the CSV instead
        return None
    if len(lengths) != len(names) or int(lengths.sum()) != cols["t"].size:
        return None
    traj, start = {}, 0
    for name, length in zip(names, lengths.tolist(), strict=True):
        traj[name] = {k: v[start : start + length] for k, v in cols.items()}
        start += length
    return traj, ((n, float(sums[0]), float(sums[1])) if n else None)
