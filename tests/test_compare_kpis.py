"""experiments/compare_kpis.py: exact by default, a rounding tolerance on request."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

from experiments.compare_kpis import compare, relative_difference

SCRIPT = Path(__file__).resolve().parents[1] / "experiments" / "compare_kpis.py"
HEADER = ["scenario", "config", "mse", "rei", "step_time_mean_ms"]


def _csv(path: Path, rows: list[list]) -> Path:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(HEADER)
        w.writerows(rows)
    return path


def _pair(tmp_path, rei_b: str, mse_b: str = "0.25", time_b: str = "9.0"):
    a = _csv(tmp_path / "a.csv", [["all", "pid/none", "0.25", "0.6723843758391893", "1.0"]])
    b = _csv(tmp_path / "b.csv", [["all", "pid/none", mse_b, rei_b, time_b]])
    return a, b


def _run(*args) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(SCRIPT), *map(str, args)]
    return subprocess.run(cmd, capture_output=True, text=True)


def test_the_same_text_is_equal_and_timing_is_left_out(tmp_path):
    out = compare(*_pair(tmp_path, "0.6723843758391893"))
    assert out["cells_differing"] == 0 and out["largest_relative_difference"] == 0.0
    assert out["columns_compared"] == 4  # scenario, config, mse, rei; not the step time


def test_a_last_bit_difference_fails_exactly_and_passes_with_a_tolerance(tmp_path):
    a, b = _pair(tmp_path, "0.6723843758391892")
    out = compare(a, b)
    assert out["cells_differing"] == out["cells_differing_beyond_rtol"] == 1
    assert out["columns_differing"] == {"rei": 1}
    assert 1e-16 < out["largest_relative_difference"] < 1e-15
    assert compare(a, b, rtol=1e-12)["cells_differing_beyond_rtol"] == 0
    assert _run(a, b).returncode == 1
    assert _run("--rtol", "1e-12", a, b).returncode == 0


def test_a_real_change_fails_whatever_the_rounding_tolerance(tmp_path):
    a, b = _pair(tmp_path, "0.6723843758391893", mse_b="0.2501")
    out = compare(a, b, rtol=1e-12)
    assert out["cells_differing_beyond_rtol"] == 1
    assert out["first_differences"][0]["column"] == "mse"
    assert _run("--rtol", "1e-12", a, b).returncode == 1


def test_text_cells_and_missing_rows_count_as_differences(tmp_path):
    assert relative_difference("nan", "NaN") == 0.0
    assert relative_difference("nan", "1.0") == relative_difference("1.0", "inf") == float("inf")
    assert relative_difference("yes", "no") == float("inf")
    a = _csv(tmp_path / "a.csv", [["all", "pid/none", "1", "1", "1"]])
    b = _csv(tmp_path / "b.csv", [["all", "mpc/none", "1", "1", "1"]])
    out = compare(a, b, rtol=1.0)
    assert out["rows_only_in_a"] == out["rows_only_in_b"] == 1
    assert _run("--rtol", "1", a, b).returncode == 1


def test_a_negative_tolerance_is_refused_in_one_line(tmp_path):
    a, b = _pair(tmp_path, "0.6723843758391893")
    r = _run("--rtol", "-1", a, b)
    assert r.returncode == 2 and "--rtol=-1.0 is not allowed: must be >= 0" in r.stderr
