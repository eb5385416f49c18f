"""CPUMonitor: busy loop vs sleep."""

from __future__ import annotations

import time

import psutil
import pytest

from cps_bench.records.monitor import CPUMonitor

NCORES = psutil.cpu_count() or 1


def _busy(seconds: float) -> None:
    t_end = time.perf_counter() + seconds
    x = 0
    while time.perf_counter() < t_end:
        x += 1


def test_busy_loop_is_measured():
    with CPUMonitor(interval=0.25) as mon:
        _busy(1.5)
    # one saturated core is 100 / NCORES; accept down to a quarter of that (shared machine)
    assert mon.mean_pct > 0.5 * 100 / NCORES * 0.5
    assert mon.mean_pct <= 100.0 + 1e-6
    assert len(mon.samples) >= 5  # ~6 periodic samples + the final one
    assert mon.elapsed_s == pytest.approx(1.5, abs=0.3)


def test_sleep_is_idle():
    with CPUMonitor() as mon:
        time.sleep(1.0)
    assert mon.mean_pct < 10.0
    assert len(mon.samples) >= 2
    assert mon.elapsed_s == pytest.approx(1.0, abs=0.3)


def test_very_short_phase_gives_a_number():
    with CPUMonitor(interval=0.5) as mon:
        _busy(0.05)
    assert len(mon.samples) == 1  # only the final sample
    assert 0.0 <= mon.mean_pct <= 100.0 + 1e-6
    assert mon.elapsed_s == pytest.approx(0.05, abs=0.1)


def test_interval_validation_and_restart():
    with pytest.raises(ValueError):
        CPUMonitor(interval=2.0)
    mon = CPUMonitor(interval=0.1)
    with mon:
        time.sleep(0.25)
    first = len(mon.samples)
    with mon:  # reusable; results reset
        pass
    assert first >= 2 and len(mon.samples) == 1


def test_cpu_seconds_count_work_not_waiting():
    with CPUMonitor(interval=0.25) as busy:
        t_end = time.process_time() + 0.4  # 0.4 CPU seconds of work, however loaded the machine
        while time.process_time() < t_end:
            pass
    with CPUMonitor(interval=0.25) as idle:
        time.sleep(0.5)
    assert busy.cpu_s == pytest.approx(0.4, abs=0.05)
    assert busy.cpu_s <= busy.elapsed_s + 0.05
    assert idle.cpu_s < 0.05
