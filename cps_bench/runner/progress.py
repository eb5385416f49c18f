"""Progress of a sweep in the launching terminal: counts, elapsed, ETA, best so far.

A thread of the launching process reads the jobs' ``job.json`` files (see
:mod:`cps_bench.records.jobs`) every ``interval`` seconds, so it works for every launcher. Without
a terminal (stderr not a TTY) it prints one line per change; in one it draws a live bar
(tqdm). Each change is also handed to ``on_update`` (the sweep's parent run logs the
counts as metrics).
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from cps_bench.records import jobs


@dataclass
class Snapshot:
    """The sweep at one moment; ``eta_s`` is NaN until a job has finished."""

    total: int
    done: int
    failed: int
    running: int
    elapsed_s: float
    eta_s: float
    best_mse: float
    best_job: str

    @property
    def ended(self) -> int:
        return self.done + self.failed

    def metrics(self) -> dict[str, float]:
        out = {
            "sweep/total": self.total,
            "sweep/done": self.done,
            "sweep/failed": self.failed,
            "sweep/running": self.running,
            "sweep/elapsed_s": self.elapsed_s,
        }
        if math.isfinite(self.eta_s):
            out["sweep/eta_s"] = self.eta_s
        if math.isfinite(self.best_mse):
            out["sweep/best_all_mse"] = self.best_mse
        return out


def hms(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    s = int(round(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


ORACLE_TAG = "-oracle__"  # in the run name of controller.oracle=true (cps_bench.run.run_name)


def snapshot(sweep_dir: Path, total: int, t0: float, parallel: int = 1) -> Snapshot:
    """Counts of the jobs that ended since ``t0`` (wall clock), ETA from their durations.

    The best job is the lowest ``all.mse`` but the oracle's (the bound of the others).
    The ETA is the remaining jobs times the mean duration of the jobs that ran to the
    end, divided by how many ran at once (``parallel``, at least the jobs running now).
    """
    done = failed = running = 0
    durations, best = [], (math.inf, "")
    for name, st in jobs.states(sweep_dir).items():
        status = st.get("status")
        mse = st.get("mse")
        ok = status in jobs.DONE and mse is not None and math.isfinite(mse)
        if ok and mse < best[0] and ORACLE_TAG not in st.get("name", name):  # not the bound
            best = (float(mse), st.get("name", name))
        if status == "RUNNING" and st.get("started", 0) >= t0:
            running += 1
        elif status in jobs.ENDED and st.get("ended", 0) >= t0:
            done += status in jobs.DONE
            failed += status in ("FAILED", "KILLED")
            if status == "FINISHED" and st.get("duration_s"):
                durations.append(float(st["duration_s"]))
    remaining = max(0, total - done - failed)
    eta = math.nan
    if durations:
        at_once = max(1, min(max(parallel, running), remaining))
        eta = remaining * (sum(durations) / len(durations)) / at_once
    if remaining == 0:
        eta = 0.0
    return Snapshot(total, done, failed, running, time.time() - t0, eta, *best)


def format_line(s: Snapshot) -> str:
    best = f"best all.mse={s.best_mse:.4g} ({s.best_job})" if s.best_job else "best: none yet"
    return (
        f"[cps_bench] sweep {s.ended}/{s.total} jobs ({s.done} done, {s.failed} failed, "
        f"{s.running} running) | elapsed {hms(s.elapsed_s)}, ETA {hms(s.eta_s)} | {best}"
    )


def use_bar() -> bool:
    """A live bar only in an interactive terminal (stderr a TTY)."""
    return sys.stderr.isatty()


class SweepProgress:
    """The progress thread of one sweep (start it, stop it at the end)."""

    def __init__(
        self,
        sweep_dir: Path,
        total: int,
        *,
        parallel: int = 1,
        interval: float = 1.0,
        on_update: Callable[[Snapshot], None] | None = None,
    ) -> None:
        self.sweep_dir, self.total, self.parallel = sweep_dir, total, parallel
        self.interval, self.on_update = interval, on_update
        self.t0 = time.time()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last: tuple | None = None
        self._bar = None

    def start(self) -> SweepProgress:
        if use_bar():
            from tqdm import tqdm

            self._bar = tqdm(total=self.total, desc="sweep", unit="job", dynamic_ncols=True)
        self._thread = threading.Thread(target=self._run, name="SweepProgress", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            self.update()

    def update(self) -> Snapshot:
        """Read the jobs' states; print and report when the counts changed."""
        s = snapshot(self.sweep_dir, self.total, self.t0, self.parallel)
        key = (s.done, s.failed, s.running)
        if key != self._last:
            self._last = key
            self._show(s)
            if self.on_update is not None:
                try:
                    self.on_update(s)
                except Exception as exc:  # a store outage must not stop the sweep
                    print(f"[cps_bench] progress not logged to the parent run: {exc}")
        return s

    def _show(self, s: Snapshot) -> None:
        if self._bar is None:
            print(format_line(s), flush=True)
            return
        self._bar.n = s.ended
        best = f"best={s.best_mse:.4g}" if s.best_job else ""
        self._bar.set_postfix_str(f"failed={s.failed} run={s.running} ETA={hms(s.eta_s)} {best}")

    def stop(self) -> Snapshot:
        """Stop the thread and show the final counts."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        s = self.update()
        if self._bar is not None:
            self._bar.close()
        return s
