"""Storage checked before work: the output folder is written to, the outputs fit its disk.

:func:`probe` creates the folder (and its parents), writes and removes a probe file of
64 KiB (a real write: permissions alone miss read-only, pseudo and full file systems);
:func:`job_bytes` estimates what one job writes (trajectories grow with episodes ×
scenarios × steps; the replay buffer in DDPG's checkpoints with ``algo.buffer_size``);
:func:`check` compares the estimate with the free space: more than the free space stops
the command before any work, more than half of it warns. The command line checks the
whole command (every job of a sweep, against ``hydra.sweep.dir``) before Hydra starts;
each job checks its own directory again before it trains or evaluates.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from cps_bench.config.schema import Config

PROBE_BYTES = 64 * 1024
TRAJ_ROW_BYTES = 200  # a trajectories.csv row: ~170 B with the PID's three gains
SUMMARY_ROW_BYTES = 40  # trajectories.summary.npz: t, r, y, attack of the first episode
PLOT_BYTES = 100_000  # plots/response_<scenario>.png: 65-90 kB
FIXED_BYTES = 1 << 20  # kpis.csv, roc.csv, .hydra/, job.json, policy.pt, train/curves.csv
TRANSITION_BYTES = 256  # one replay-buffer transition in DDPG's checkpoint.pt (~170 B)
CHECKPOINT_COPIES = 3  # checkpoint.pt, checkpoint.prev.pt and the one being written
PPO_CHECKPOINT_BYTES = 400_000  # networks, optimisers, env state (~190 kB)
WARN_SHARE = 0.5  # warn when the outputs take more than this share of the free space


def human(n: float) -> str:
    """``n`` bytes as ``12.3 MB`` (powers of 1000)."""
    for unit in ("B", "kB", "MB", "GB"):
        if abs(n) < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} TB"  # pragma: no cover - the loop returns at GB


def _first_existing(path: Path) -> Path:
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def probe(folder: Path, *, keep: bool = True) -> str | None:
    """Why ``folder`` cannot hold a job's files, or None.

    Creates ``folder`` with its parents, writes a probe file of 64 KiB and removes it;
    ``keep=False`` removes the folders it created too (a check before Hydra creates them).
    """
    folder = Path(folder)
    created = []
    cur = folder
    while not cur.exists() and cur != cur.parent:
        created.append(cur)
        cur = cur.parent
    try:
        if cur.exists() and not cur.is_dir():
            return f"{cur} is not a folder"
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f".cps_bench_probe.{os.getpid()}"
        try:
            with path.open("wb") as f:
                f.write(b"\0" * PROBE_BYTES)
        finally:
            with contextlib.suppress(OSError):
                path.unlink()
    except OSError as exc:
        where = Path(exc.filename) if exc.filename else folder
        if where.name.startswith(".cps_bench_probe."):
            where = where.parent
        return f"{where} cannot be written ({exc.strerror or exc})"
    finally:
        if not keep:
            for d in created:  # deepest first
                with contextlib.suppress(OSError):
                    d.rmdir()
    return None


def job_bytes(cfg: Config, seeds: int | None = None) -> int:
    """What one job of ``cfg`` writes, estimated from above (a seed set: all its seeds, or
    ``seeds`` of them)."""
    n_scen = len(cfg.eval.scenarios) + len(cfg.eval.heldout)
    steps = cfg.episode.steps
    rows = cfg.eval.episodes * n_scen * steps
    per_seed = rows * TRAJ_ROW_BYTES + n_scen * (steps * SUMMARY_ROW_BYTES + PLOT_BYTES)
    per_seed += FIXED_BYTES
    if seeds is None:
        seeds = len(cfg.seeds) if getattr(cfg, "seeds", None) else 1
    ckpt = 0
    if cfg.algo.name == "ddpg" and getattr(cfg.algo, "checkpoint_buffer", False):
        ckpt = cfg.algo.buffer_size * TRANSITION_BYTES
    elif cfg.algo.name != "none":
        ckpt = PPO_CHECKPOINT_BYTES
    return seeds * (per_seed + CHECKPOINT_COPIES * ckpt)


def free_bytes(folder: Path) -> int | None:
    """Free bytes on the disk of ``folder`` (or of its first existing parent)."""
    try:
        return shutil.disk_usage(_first_existing(Path(folder))).free
    except OSError:
        return None


def check(folder: Path, need: int, *, keep: bool = True) -> tuple[str | None, str | None]:
    """``(error, warning)`` of writing ``need`` bytes into ``folder`` (:func:`probe` first).

    The error when the folder cannot be written or ``need`` exceeds its free space; the
    warning when ``need`` is more than half of it.
    """
    why = probe(folder, keep=keep)
    if why is not None:
        return why, None
    free = free_bytes(folder)
    if free is None:
        return None, None
    if need > free:
        return (
            f"the outputs need about {human(need)}, {human(free)} free on its disk "
            "(fewer eval.episodes or scenarios, or another folder)",
            None,
        )
    if need > WARN_SHARE * free:
        return None, f"the outputs need about {human(need)} of the {human(free)} free in {folder}"
    return None, None
