"""Detection KPIs by hand on scripted alarm / attack-flag sequences."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cps_bench.evaluation.kpi_detection import detection_kpis, mean_rows, no_detector, onsets


def _b(rows):
    return np.array(rows, dtype=bool)


def test_onsets_are_rising_edges():
    a = _b([[1, 1, 0, 1, 0, 0, 1]])
    assert onsets(a).astype(int).tolist() == [[1, 0, 0, 1, 0, 0, 1]]


def test_hit_miss_false_alarm_and_delay_by_hand():
    Ts = 0.5
    attack = _b(
        [
            [0, 0, 1, 1, 1, 1, 0, 0],  # window [2, 6)
            [0, 0, 0, 1, 1, 0, 0, 0],  # window [3, 5)
            [0, 0, 1, 1, 0, 0, 0, 0],  # window [2, 4)
        ]
    )
    alarm = _b(
        [
            [0, 0, 0, 0, 1, 1, 1, 0],  # hit, onset at 4: delay 2 steps = 1.0 s
            [0, 1, 1, 0, 0, 0, 0, 1],  # miss (alarm off in the window); 2 false onsets (1, 7)
            [0, 0, 1, 0, 0, 1, 0, 0],  # hit at 2 (delay 0); false onset at 5
        ]
    )
    k = detection_kpis(alarm, attack, Ts)
    assert k["det_rate"] == pytest.approx(2 / 3)
    assert k["det_delay_s"] == pytest.approx((1.0 + 0.0) / 2)
    unflagged_min = (4 + 6 + 6) * Ts / 60.0
    assert k["false_alarms_per_min"] == pytest.approx(3 / unflagged_min)


def test_alarm_raised_before_the_window_is_not_a_detection():
    attack = _b([[0, 0, 1, 1, 0]])
    alarm = _b([[0, 1, 1, 1, 0]])  # on before k_a and held through the window
    k = detection_kpis(alarm, attack, 0.1)
    assert k["det_rate"] == 0.0 and math.isnan(k["det_delay_s"])
    assert k["false_alarms_per_min"] == pytest.approx(1 / (3 * 0.1 / 60))


def test_no_attack_gives_nan_detection_rate_and_counts_false_alarms():
    alarm = _b([[0, 1, 0, 1, 1], [0, 0, 0, 0, 0]])
    k = detection_kpis(alarm, np.zeros_like(alarm), 6.0)  # 10 steps = 1 min
    assert math.isnan(k["det_rate"]) and math.isnan(k["det_delay_s"])
    assert k["false_alarms_per_min"] == pytest.approx(2.0)


def test_shapes_must_match_and_all_row_ignores_nan():
    with pytest.raises(ValueError, match="one shape"):
        detection_kpis(_b([[0, 1]]), _b([[0, 1, 1]]), 0.1)
    rows = [no_detector(), {"det_rate": 1.0, "false_alarms_per_min": 0.5, "det_delay_s": 2.0}]
    rows.append(
        {"det_rate": float("nan"), "false_alarms_per_min": 1.5, "det_delay_s": float("nan")}
    )
    rows[1].update(iso_decided=0.5, iso_acc=1.0)  # the isolation KPIs: only where given
    m = mean_rows(rows)
    want = {"det_rate": 1.0, "false_alarms_per_min": 1.0, "det_delay_s": 2.0}
    assert {k: m[k] for k in want} == want
    assert m["iso_decided"] == 0.5 and m["iso_acc"] == 1.0
    assert set(m) == set(want) | {"iso_decided", "iso_acc"}
    assert all(math.isnan(v) for v in mean_rows([no_detector()]).values())
