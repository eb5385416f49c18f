"""The report's summary of trajectories.csv: the same numbers as parsing the file, and taken
only while the file has the bytes it was written for."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cps_bench.evaluation import traj_summary
from cps_bench.evaluation.evaluate import EvalResult, ScenarioResult, write_csvs
from cps_bench.report import build as report
from cps_bench.runner import sync

E, N, TS = 3, 40, 0.1


def _arrays(rng: np.random.Generator, nan_at: int | None) -> dict[str, np.ndarray]:
    """float32 values of many magnitudes (what an evaluation records), NaN/inf cells."""
    y = (rng.standard_normal((E, N)) * 10.0 ** rng.integers(-6, 3, (E, N))).astype(np.float32)
    if nan_at is not None:
        y[1, nan_at] = np.nan
        y[2, nan_at + 1] = np.inf
    r = (1.0 + 0.1 * rng.standard_normal((E, N))).astype(np.float32)
    return {
        "r": r,
        "y": y,
        "y_meas": y + np.float32(0.5),
        "u": rng.standard_normal((E, N)).astype(np.float32),
        "d": (0.1 * rng.standard_normal((E, N))).astype(np.float32),
        "tau": np.full((E, N), 1.6, np.float32),
        "attack": (rng.random((E, N)) < 0.3).astype(np.float32),
        "params": rng.random((E, N, 3)).astype(np.float32),
        "k_a": np.array([5, 7, 9]),
        "k_b": np.array([20, 25, 30]),
    }


def _result(names=("none", "fdi", "dos"), seed: int = 0) -> EvalResult:
    rng = np.random.default_rng(seed)
    scen = [
        ScenarioResult(name, _arrays(rng, 3 + i if i else None), ("kp", "ki", "kd"), {})
        for i, name in enumerate(names)
    ]
    return EvalResult(scen, step_time_max_ms=0.5, Ts=TS, window=None, rows=[])


def _same(a, b) -> None:
    """Two ``read_trajectories`` results are equal: keys, order, every float (NaN = NaN)."""
    (ta, ea), (tb, eb) = a, b
    assert list(ta) == list(tb)
    for sc in ta:
        assert list(ta[sc]) == list(tb[sc])
        for k in ta[sc]:
            np.testing.assert_array_equal(ta[sc][k], tb[sc][k], strict=True)
    assert ea == eb  # exact: the same sums in the same order


def test_summary_gives_what_parsing_the_file_gives(tmp_path):
    traj, _ = write_csvs(_result(), tmp_path)
    summary = traj_summary.path_of(traj)
    assert summary.name == "trajectories.summary.npz" and summary.is_file()
    from_summary = traj_summary.read(traj)
    assert from_summary is not None
    parsed = report._trajectory_columns(traj.read_text())
    _same(from_summary, parsed)
    _same(from_summary, report._trajectory_rows(traj))
    _same(report.read_trajectories(traj), parsed)
    n, s1, _ = from_summary[1]
    assert n == 3 * E * N - 4  # a NaN and an inf row in two scenarios left out
    assert math.isfinite(s1)


def test_summary_is_not_taken_for_other_bytes(tmp_path):
    """An edited file is parsed again: its own numbers, not the summary's."""
    traj, _ = write_csvs(_result(), tmp_path)
    lines = traj.read_text().splitlines()
    cells = lines[1].split(",")
    cells[5] = "123.5"  # y of the first row: the first episode of "none"
    lines[1] = ",".join(cells)
    traj.write_text("\n".join(lines) + "\n")
    assert traj_summary.read(traj) is None
    got = report.read_trajectories(traj)
    assert got[0]["none"]["y"][0] == 123.5
    _same(got, report._trajectory_columns(traj.read_text()))


@pytest.mark.parametrize("damage", ["garbage", "empty", "other_version"])
def test_damaged_summary_falls_back_to_the_file(tmp_path, damage):
    traj, _ = write_csvs(_result(), tmp_path)
    summary = traj_summary.path_of(traj)
    if damage == "garbage":
        summary.write_bytes(b"not an npz file")
    elif damage == "empty":
        summary.write_bytes(b"")
    else:
        with np.load(summary) as z:
            fields = dict(z)
        fields["version"] = np.int64(traj_summary.VERSION + 1)
        with summary.open("wb") as f:
            np.savez(f, **fields)
    assert traj_summary.read(traj) is None
    _same(report.read_trajectories(traj), report._trajectory_columns(traj.read_text()))


def test_no_summary_where_the_reader_would_not_take_the_file(tmp_path):
    """A scenario twice: the reader merges its rows, so the summary is not written (and an
    older one of the same directory is removed)."""
    traj, _ = write_csvs(_result(), tmp_path)
    assert traj_summary.path_of(traj).is_file()
    traj, _ = write_csvs(_result(names=("none", "fdi", "none"), seed=1), tmp_path)
    assert not traj_summary.path_of(traj).exists()
    _same(report.read_trajectories(traj), report._trajectory_rows(traj))


def test_summary_of_a_result_without_scenarios(tmp_path):
    traj, _ = write_csvs(_result(names=()), tmp_path)
    assert report.read_trajectories(traj) == ({}, None)
    assert traj_summary.read(traj) == ({}, None)


def test_sync_does_not_log_the_summary(tmp_path):
    write_csvs(_result(), tmp_path / "eval")
    logged = [name for _, _, name in sync._artifacts(tmp_path)]
    assert "eval/trajectories.csv" in logged and "eval/kpis.csv" in logged
    assert not any(name.endswith(traj_summary.SUFFIX) for name in logged)
