"""The current process: who it is (host, pid), whether another one still runs, and its CPU
usage sampled in a background thread."""

from __future__ import annotations

import os
import socket
import threading
import time
from types import TracebackType

import psutil


def process_identity() -> dict[str, str]:
    """``host``, ``pid`` and the process start time (tells a reused pid apart)."""
    return {
        "host": socket.gethostname(),
        "pid": str(os.getpid()),
        "pid_started": f"{psutil.Process().create_time():.3f}",
    }


def process_alive(host: str | None, pid: str | None, started: str | None = None) -> bool | None:
    """Whether the process that wrote these tags still runs (None: it is on another host)."""
    if host != socket.gethostname():
        return None
    try:
        proc = psutil.Process(int(pid or -1))
        if proc.status() == psutil.STATUS_ZOMBIE:
            return False
        return started is None or abs(proc.create_time() - float(started)) < 1.0
    except (psutil.Error, ValueError):
        return False


def _cpu_seconds(proc: psutil.Process) -> float:
    t = proc.cpu_times()
    return t.user + t.system


class CPUMonitor:
    """Context manager sampling this process's CPU usage while its block runs.

    A daemon thread calls ``psutil.Process().cpu_percent(interval=None)`` every ``interval``
    seconds; a final sample is taken at exit so even very short blocks get a number. Each
    sample is normalised so that 100 % means all cores busy (divided by the core count).

    Attributes (valid after exit):
        samples: normalised CPU percentages, one per sample, in order.
        mean_pct: mean CPU usage over the block, each sample weighted by the wall time it
            covers (so the short final sample does not skew it); 0.0 if nothing was sampled.
        max_pct: largest sample.
        elapsed_s: wall time of the block in seconds.
        cpu_s: CPU seconds (user + system, all threads) the process used during the block;
            unlike ``mean_pct`` it does not depend on what else runs on the machine.

    Args:
        interval: sampling period in seconds (default 0.5 s, i.e. 2 Hz; must be <= 1 s).
        ncores: cores used for normalisation; default ``psutil.cpu_count()``.

    Examples:
        >>> with CPUMonitor() as mon:
        ...     train()
        >>> mon.mean_pct, mon.elapsed_s
    """

    def __init__(self, interval: float = 0.5, ncores: int | None = None) -> None:
        if not 0 < interval <= 1.0:
            raise ValueError(f"interval must be in (0, 1] s (>= 1 Hz), got {interval!r}")
        self.interval = float(interval)
        self.ncores = int(ncores or psutil.cpu_count() or 1)
        self.samples: list[float] = []
        self._durations: list[float] = []
        self.elapsed_s = 0.0
        self.cpu_s = 0.0
        self._cpu0 = 0.0
        self._proc: psutil.Process | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._t0 = 0.0
        self._t_last = 0.0

    # ------------------------------------------------------------------ sampling
    def _sample(self) -> None:
        with self._lock:
            assert self._proc is not None
            pct = self._proc.cpu_percent(interval=None)
            now = time.perf_counter()
            self.samples.append(pct / self.ncores)
            self._durations.append(now - self._t_last)
            self._t_last = now

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            self._sample()

    # ------------------------------------------------------------------ context manager
    def start(self) -> CPUMonitor:
        """Start sampling (also done by ``__enter__``); resets previous results."""
        if self._thread is not None:
            raise RuntimeError("CPUMonitor is already running")
        self.samples, self._durations, self.elapsed_s, self.cpu_s = [], [], 0.0, 0.0
        # own Process object: psutil keeps the last-call state per object
        self._proc = psutil.Process()
        self._cpu0 = _cpu_seconds(self._proc)
        self._proc.cpu_percent(interval=None)  # prime; the first call always returns 0.0
        self._t0 = self._t_last = time.perf_counter()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="CPUMonitor", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop sampling, take the final sample and set ``elapsed_s``."""
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join()
        self._thread = None
        self._sample()
        self.elapsed_s = time.perf_counter() - self._t0
        self.cpu_s = _cpu_seconds(self._proc) - self._cpu0

    def __enter__(self) -> CPUMonitor:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    # ------------------------------------------------------------------ results
    @property
    def mean_pct(self) -> float:
        """Wall-time-weighted mean of :attr:`samples` (100 % = all cores)."""
        with self._lock:
            total = sum(self._durations)
            if not self.samples:
                return 0.0
            if total <= 0:
                return sum(self.samples) / len(self.samples)
            return sum(s * d for s, d in zip(self.samples, self._durations)) / total

    @property
    def max_pct(self) -> float:
        """Largest sample (100 % = all cores); 0.0 if nothing was sampled."""
        with self._lock:
            return max(self.samples, default=0.0)
