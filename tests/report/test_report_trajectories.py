"""The report's trajectory reader: numpy columns where it can, row by row where not, one result."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from cps_bench.report import build as report

HEADER = "scenario,episode,k,t,r,y,y_meas,u,tau,attack,k_a,k_b,kp,ki,kd,w_y,w_du,alarm,det_stat"


def _cell(x: float) -> str:
    return repr(float(x))


def _rows(rng: np.random.Generator) -> list[str]:
    """Three scenarios interleaved in blocks, episodes out of order (a smaller one later),
    float32 values printed as doubles (what the writer writes), NaN cells, t missing once."""
    lines = []
    for sc, episodes in (("none", [1, 0]), ("fdi", [2, 3]), ("none", [2]), ("dos", [0, 1])):
        for ep in episodes:
            for k in range(300):
                r = np.float32(1.0 + 0.1 * rng.standard_normal())
                y = np.float32(rng.standard_normal() * 10.0 ** rng.integers(-6, 3))
                t = "nan" if (sc, ep, k) == ("fdi", 2, 5) else _cell(0.1 * k)
                y_cell = "nan" if k == 7 else _cell(y)
                cells = [sc, str(ep), str(k), t, _cell(r), y_cell, _cell(y), "0.5", "1.6",
                         str(int(k > 20)), "10", "20", "1.0", "0.5", "0.05", "", "", "", ""]  # fmt: skip
                lines.append(",".join(cells))
    return lines


def _set(line: str, i: int, value: str) -> str:
    cells = line.split(",")
    cells[i] = value
    return ",".join(cells)


def _same(a, b) -> None:
    (ta, ea), (tb, eb) = a, b
    assert ea == eb  # exact: n, Σ|e| and Σe² to the last bit
    assert list(ta) == list(tb)
    for sc in ta:
        assert list(ta[sc]) == list(tb[sc])
        for key in ta[sc]:
            assert ta[sc][key].dtype == tb[sc][key].dtype
            np.testing.assert_array_equal(ta[sc][key], tb[sc][key])


@pytest.fixture
def no_row_reader(monkeypatch):
    """Fail if read_trajectories falls back to the row reader."""
    rows = report._trajectory_rows

    def refuse(path):
        raise AssertionError(f"{path} read row by row")

    monkeypatch.setattr(report, "_trajectory_rows", refuse)
    return rows


def test_columns_equal_rows(tmp_path: Path, no_row_reader):
    lines = _rows(np.random.default_rng(0))
    path = tmp_path / "trajectories.csv"
    path.write_text("\n".join([HEADER, *lines]) + "\n")
    got = report.read_trajectories(path)
    _same(got, no_row_reader(path))
    traj, (n, s1, _) = got
    assert list(traj) == ["none", "fdi", "dos"]  # first appearance
    assert len(traj["none"]["t"]) == 300  # episode 0 of "none", which came after episode 1
    assert traj["fdi"]["t"][5] == 5.0  # t missing: the step index k
    assert n == len(lines) - 7  # the NaN y cell of each of the 7 episodes left out
    ys = np.array([float(line.split(",")[5]) for line in lines])
    rs = np.array([float(line.split(",")[4]) for line in lines])
    e = np.abs(rs - ys)[np.isfinite(ys)]
    seq = 0.0
    for x in e:
        seq += x
    assert s1 == seq
    # these data tell the orders apart: a pairwise or exact sum would fail the comparison
    assert float(np.sum(e)) != seq or math.fsum(e) != seq


@pytest.mark.parametrize(
    "edit",
    [
        lambda h, rows: (h, [_set(rows[0], 5, ""), *rows[1:]]),  # an empty y cell
        lambda h, rows: (h, [rows[0], rows[1].replace(",0.5,", ",", 1), *rows[2:]]),  # short row
        lambda h, rows: (h, [rows[0].replace("none", '"none"', 1), *rows[1:]]),  # quotes
        lambda h, rows: (h, [_set(rows[0], 4, "x"), *rows[1:]]),  # an r cell not a number
        lambda h, rows: (  # scenario not the first column
            ",".join(h.split(",")[1:] + ["scenario"]),
            [",".join(r.split(",")[1:] + [r.split(",")[0]]) for r in rows],
        ),
    ],
    ids=["empty-cell", "short-row", "quoted", "not-a-number", "scenario-last"],
)
def test_what_the_columns_refuse_is_read_by_rows(tmp_path: Path, edit):
    header, lines = edit(HEADER, _rows(np.random.default_rng(1)))
    path = tmp_path / "trajectories.csv"
    path.write_text("\n".join([header, *lines]) + "\n")
    with pytest.raises(ValueError):
        report._trajectory_columns(path.read_text())
    _same(report.read_trajectories(path), report._trajectory_rows(path))


def test_optional_columns_and_empty_files(tmp_path: Path, no_row_reader):
    keep = ["scenario", "episode", "t", "r", "y"]  # no k, no attack: NaN as in the row reader
    idx = [HEADER.split(",").index(c) for c in keep]
    lines = [",".join(r.split(",")[i] for i in idx) for r in _rows(np.random.default_rng(2))]
    path = tmp_path / "trajectories.csv"
    path.write_text("\n".join([",".join(keep), *lines]) + "\n")
    got = report.read_trajectories(path)
    _same(got, no_row_reader(path))
    assert np.isnan(got[0]["fdi"]["t"][5]) and np.isnan(got[0]["none"]["attack"]).all()
    for text in ("", HEADER + "\n"):
        path.write_text(text)
        assert report.read_trajectories(path) == ({}, None) == no_row_reader(path)


def test_a_hash_is_text_not_a_comment(tmp_path: Path, no_row_reader):
    lines = [line.replace("fdi,", "fdi#2,", 1) for line in _rows(np.random.default_rng(3))]
    lines = [_set(line, 18, "# note") for line in lines]  # the last column, after every used one
    path = tmp_path / "trajectories.csv"
    path.write_text("\n".join([HEADER, *lines]) + "\n")
    got = report.read_trajectories(path)
    _same(got, no_row_reader(path))
    assert list(got[0]) == ["none", "fdi#2", "dos"]
