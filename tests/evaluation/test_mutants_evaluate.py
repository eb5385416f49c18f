"""The evaluation's outputs on a small hand-made result: trajectories.csv, kpis.csv,
roc.csv, the terminal table, and the controller timing."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from cps_bench.config.schema import load
from cps_bench.evaluation import kpi, kpi_detection
from cps_bench.evaluation.detection import ROC_COLUMNS
from cps_bench.evaluation.evaluate import (
    CSV_COLUMNS,
    EvalResult,
    ScenarioResult,
    format_table,
    step_times_ms,
    write_csvs,
)

E, N, TS = 2, 3, 0.1


def _arrays(offset: float, n_par: int, detector: bool) -> dict[str, np.ndarray]:
    """Distinct values per field, episode and step, so a swapped column shows."""
    grid = np.arange(E * N, dtype=float).reshape(E, N)
    a = {
        "r": 1.0 + offset + grid,
        "y": 0.25 + offset + grid,
        "y_meas": 0.5 + offset + grid,
        "u": 0.125 + offset + grid,
        "d": 0.0625 + offset + grid,
        "tau": 2.0 + offset + grid,
        "attack": (grid % 2 == 1).astype(float),
        "params": np.stack([grid + 10.0 * (j + 1) for j in range(n_par)], axis=-1),
        "k_a": np.array([1, 0]),
        "k_b": np.array([2, 3]),
    }
    if detector:
        a["alarm"] = (grid >= 4).astype(float)
        a["det_stat"] = 0.5 * grid
    return a


def _row(name: str, value: float) -> dict:
    return {"scenario": name, **{c: value for c in CSV_COLUMNS if c != "scenario"}}


def _roc(scenario: str, factor: float) -> dict:
    return {
        "scenario": scenario,
        "factor": factor,
        "threshold": 2.0 * factor,
        "det_rate": 0.5,
        "false_alarms_per_min": 1.25,
        "det_delay_s": 0.3,
    }


def _result() -> EvalResult:
    pid = ScenarioResult("fdi", _arrays(0.0, 3, False), ("kp", "ki", "kd"), {})
    mpc = ScenarioResult(
        "dos",
        _arrays(100.0, 2, True),
        ("w_y", "w_du"),
        {},
        roc=[_roc("dos", 1.0), _roc("dos", 2.0)],
    )
    rows = [_row("fdi", 1.5), _row("dos", 2.5), _row("all", 2.0)]
    return EvalResult([pid, mpc], step_time_max_ms=0.5, Ts=TS, window=None, rows=rows)


def _read(path):
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def test_write_csvs_trajectories_by_hand(tmp_path):
    res = _result()
    traj, kpis = write_csvs(res, tmp_path / "eval")
    assert traj == tmp_path / "eval" / "trajectories.csv"
    rows = _read(traj)
    assert len(rows) == 2 * E * N
    for row in rows:
        sc = res.scenarios[0] if row["scenario"] == "fdi" else res.scenarios[1]
        e, k = int(row["episode"]), int(row["k"])
        off = 0.0 if sc.scenario == "fdi" else 100.0
        g = e * N + k
        assert float(row["t"]) == pytest.approx(k * TS)
        assert float(row["r"]) == 1.0 + off + g
        assert float(row["y"]) == 0.25 + off + g
        assert float(row["y_meas"]) == 0.5 + off + g
        assert float(row["u"]) == 0.125 + off + g
        assert float(row["tau"]) == 2.0 + off + g
        assert int(row["attack"]) == g % 2
        assert (int(row["k_a"]), int(row["k_b"])) == ((1, 2) if e == 0 else (0, 3))
        if sc.scenario == "fdi":  # PID: gains, no weights, no detector
            assert [float(row[p]) for p in ("kp", "ki", "kd")] == [g + 10, g + 20, g + 30]
            assert [row["w_y"], row["w_du"], row["alarm"], row["det_stat"]] == ["", "", "", ""]
        else:  # MPC: weights, no gains, a detector
            assert [row["kp"], row["ki"], row["kd"]] == ["", "", ""]
            assert [float(row["w_y"]), float(row["w_du"])] == [g + 10, g + 20]
            assert int(row["alarm"]) == int(g >= 4)
            assert float(row["det_stat"]) == 0.5 * g
    kp = _read(kpis)
    assert [r["scenario"] for r in kp] == ["fdi", "dos", "all"]
    assert [float(r["mse"]) for r in kp] == [1.5, 2.5, 2.0]


def _cell_by_cell(result: EvalResult) -> str:
    """trajectories.csv as the former writer made it: one csv row per step, each cell formatted
    on its own (``repr(float(x))``, ``int(x)``)."""
    import io

    out = io.StringIO()
    w = csv.writer(out)
    w.writerow(["scenario", "episode", "k", "t", "r", "y", "y_meas", "u", "d", "tau", "attack",
                "k_a", "k_b", "kp", "ki", "kd", "w_y", "w_du", "alarm", "det_stat"])  # fmt: skip
    for res in result.scenarios:
        a, idx = res.arrays, {n: i for i, n in enumerate(res.param_names)}
        for e in range(a["y"].shape[0]):
            for k in range(a["y"].shape[1]):
                par = [repr(float(a["params"][e, k, idx[p]])) if p in idx else ""
                       for p in ("kp", "ki", "kd", "w_y", "w_du")]  # fmt: skip
                det = ([int(a["alarm"][e, k]), repr(float(a["det_stat"][e, k]))]
                       if "alarm" in a else ["", ""])  # fmt: skip
                w.writerow([res.scenario, e, k, repr(round(k * result.Ts, 10)),
                            *(repr(float(a[f][e, k]))
                              for f in ("r", "y", "y_meas", "u", "d", "tau")),
                            int(a["attack"][e, k]), int(a["k_a"][e]), int(a["k_b"][e]),
                            *par, *det])  # fmt: skip
    return out.getvalue()


@pytest.mark.parametrize("name", ["fdi", 'odd,"name'])
def test_write_csvs_trajectories_text_is_the_cell_by_cell_text(tmp_path, name):
    """The column-wise writer gives the very bytes of formatting each cell on its own, for
    float32-valued draws (long reprs), a detector, and a scenario name csv has to quote."""
    rng = np.random.default_rng(3)
    res = _result()
    res.scenarios[0].scenario = name
    for sc in res.scenarios:
        for key in ("r", "y", "y_meas", "u", "d", "tau", "params", "det_stat"):
            if key in sc.arrays:
                draw = rng.normal(size=sc.arrays[key].shape).astype(np.float32)
                sc.arrays[key] = draw.astype(np.float64)
    res.Ts = 0.1
    traj, _ = write_csvs(res, tmp_path)
    assert traj.read_bytes().decode() == _cell_by_cell(res)


def test_write_csvs_writes_roc_rows(tmp_path):
    write_csvs(_result(), tmp_path)
    with (tmp_path / "roc.csv").open(newline="") as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == ROC_COLUMNS
    assert rows[1:] == [
        ["dos", "1.0", "2.0", "0.5", "1.25", "0.3"],
        ["dos", "2.0", "4.0", "0.5", "1.25", "0.3"],
    ]


def test_write_csvs_without_detector_writes_no_roc(tmp_path):
    res = _result()
    res.scenarios[1].roc = []
    write_csvs(res, tmp_path)
    assert not (tmp_path / "roc.csv").exists()
    assert (tmp_path / "trajectories.csv").exists() and (tmp_path / "kpis.csv").exists()


def test_format_table_labels_the_kpis_by_their_keys():
    rows = [
        {
            **{k: 0.1 * (i + 1) for i, k in enumerate(kpi.KPI_COLUMNS)},
            "scenario": "fdi",
            "mpc_fallbacks": 3,
        }
    ]
    rows[0].update(kpi_detection.no_detector())
    lines = format_table(rows).splitlines()
    header, cells = lines[0].split(), lines[1].split()
    assert len(lines) == 2 and len(header) == len(cells)
    for key in ("mse", "iae", "du", "adc_ratio", "mam", "rei", "t_rec_s", "recovered"):
        assert header.count(key) == 1, key
        assert float(cells[header.index(key)]) == pytest.approx(rows[0][key], rel=1e-3)
    assert cells[header.index("fallbacks")] == "3"
    assert "det_rate" not in header  # no detector: its columns are left out


def test_step_times_are_positive_durations():
    cfg = load(["controller=pid", "eval.timing_steps=20"])
    ms = step_times_ms(cfg, policy=None, norm_state=None, seed=0)
    assert ms.shape == (20,) and np.isfinite(ms).all()
    assert ms.min() > 0.0 and ms.max() < 1000.0  # a PID step is micro- to milliseconds
