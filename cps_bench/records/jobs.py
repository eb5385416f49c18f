"""The state of one sweep job on disk: ``<job dir>/job.json``.

A job writes it when it starts (``RUNNING``, with its host, pid and configuration hash)
and when it ends (``FINISHED``, ``SKIPPED``, ``FAILED``; duration, ``all.mse``, MLflow
run id, what could not be logged). The launching process reads these files for the
sweep's progress line, the end-of-sweep clean-up and ``cps-bench sync``; they
work the same for every launcher (in-process, joblib, submitit, SLURM), since every
launcher shares the sweep directory with its jobs.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import socket
import time
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from cps_bench.records import atomic
from cps_bench.records.monitor import process_alive, process_identity  # noqa: F401  (a job's tags)

JOB_FILE = "job.json"
DONE = ("FINISHED", "SKIPPED")
ENDED = ("FINISHED", "SKIPPED", "FAILED", "KILLED")
_NOT_HASHED = ("tracking",)  # where a run is logged does not change what it computes


def config_hash(dcfg: DictConfig | dict) -> str:
    """A stable hash of a job's composed configuration (``tracking`` left out)."""
    data = OmegaConf.to_container(dcfg, resolve=True) if OmegaConf.is_config(dcfg) else dcfg
    data = {k: v for k, v in dict(data).items() if k not in _NOT_HASHED and k != "hydra"}
    text = json.dumps(data, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def write_state(job_dir: Path, **fields: Any) -> dict:
    """Merge ``fields`` into ``<job_dir>/job.json`` (written atomically; a field of value
    :data:`DROP` is removed); return the state."""
    state = read_state(job_dir) or {}
    state.update(fields, updated=time.time())
    for key in [k for k, v in state.items() if v is DROP]:
        del state[key]
    atomic.write_text(job_dir / JOB_FILE, json.dumps(state, indent=2, default=str))
    return state


DROP = object()
"""A field value for :func:`write_state` that removes the field."""
CLEARED = dict.fromkeys(("ended", "error", "fault", "kpis_logged"), DROP)
"""What a job starting again clears of its directory's former state."""


def end_own(job_dir: Path, status: str, **fields: Any) -> bool:
    """End the state of a job this process runs (``RUNNING`` with this pid) as ``status``
    with ``fields``; True if it did (a state of another process, or none, is left)."""
    state = read_state(job_dir) or {}
    if state.get("status") != "RUNNING" or state.get("pid") != str(os.getpid()):
        return False
    write_state(job_dir, status=status, **fields)
    return True


def take_over(job_dir: Path, uri: str | None, key: str, say=print) -> str | None:
    """A job starting in ``job_dir``: a state left RUNNING by a process that is gone (SIGKILL,
    out of memory) is ended KILLED, with its MLflow run (on ``uri``; None: tracking off).

    Raises ``Fault`` when the process of a RUNNING state still runs on this host (two jobs
    in one folder). Returns the run id of the directory's former run when that run did not
    finish (``train.resume=true`` continues it), else None.
    """
    from cps_bench.records import tracking
    from cps_bench.records.faults import Fault

    state = read_state(job_dir) or {}
    rid = state.get("run_id")
    if state.get("status") == "RUNNING":
        host, pid = state.get("host"), state.get("pid")
        ours = host == socket.gethostname() and pid == str(os.getpid())
        alive = process_alive(host, pid, state.get("pid_started"))
        if alive and not ours:
            raise Fault(f"{key} is not allowed: {job_dir} is in use by a running job "
                        f"(host {host}, pid {pid})")  # fmt: skip
        if alive is None:
            say(f"[cps_bench] warning: {job_dir}/{JOB_FILE} is RUNNING on host {host}: "
                "cannot tell whether it still runs there; going on")  # fmt: skip
        else:
            reason = (
                f"its process (host {host}, pid {pid}) is gone: killed (SIGKILL, out of memory)"
            )
            ended = False
            if rid and uri is not None:
                try:
                    ended = tracking.end_orphan(uri, rid, reason)
                except Exception as exc:
                    if not tracking.is_outage(exc):
                        raise
            write_state(job_dir, status="KILLED", ended=time.time(), error=reason,
                        fault="killed")  # fmt: skip
            run = f" and MLflow run {rid}" if ended else ""
            say(f"[cps_bench] ended the job left RUNNING in {job_dir}{run} as KILLED: {reason}")
    if not rid or uri is None:
        return None
    try:
        status = tracking.run_status(uri, rid)
    except Exception as exc:
        if not tracking.is_outage(exc):
            raise
        return None
    return rid if status in ("KILLED", "FAILED", "RUNNING") else None


def read_state(job_dir: Path) -> dict | None:
    """The job's state, or None when it has not started (or the file is unreadable)."""
    path = job_dir / JOB_FILE
    with contextlib.suppress(OSError, ValueError):
        return json.loads(path.read_text())
    return None


def states(sweep_dir: Path) -> dict[str, dict]:
    """``{job dir name: state}`` of every job of a sweep that has started."""
    out = {}
    for path in sorted(sweep_dir.glob(f"*/{JOB_FILE}")):
        state = read_state(path.parent)
        if state is not None:
            out[path.parent.name] = state
    return out


def members(job_dir: Path) -> list[Path]:
    """The seed directories of a seed-set job (``[]`` for a single-seed job)."""
    state = read_state(job_dir) or {}
    return [job_dir / name for name in state.get("members") or []]


def expand_sets(dirs: list[Path]) -> list[Path]:
    """Job directories with every seed set replaced by its seed directories (one per run)."""
    out: list[Path] = []
    for d in dirs:
        out.extend(members(d) or [d])
    return out


def run_states(sweep_dir: Path) -> dict[str, dict]:
    """``{path below the sweep dir: state}`` of every run: a set's seeds one by one."""
    out = {}
    for name, state in states(sweep_dir).items():
        inner = state.get("members") or []
        if not inner:
            out[name] = state
        for m in inner:
            st = read_state(sweep_dir / name / m)
            if st is not None:
                out[f"{name}/{m}"] = st
    return out
