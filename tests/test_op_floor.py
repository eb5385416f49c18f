"""experiments/op_floor.py: the call count of a step and the floor computed from it."""

from __future__ import annotations

from cps_bench.config import load
from experiments.op_floor import OVERRIDES, count_calls, floor_row


def test_calls_are_counted_by_component_and_kind():
    cfg = load(OVERRIDES)
    total, kinds, by_function = count_calls(cfg, 4, steps=5)
    assert abs(sum(by_function.values()) - total) < 1e-9
    assert by_function["envs/channel.py:measure"] >= 10  # the FIFO's scatter and gather
    assert "controllers/pid.py:pid_law" in by_function
    assert 0 < kinds["views"] < total and 0 < kinds["metadata"] < total


def test_floor_is_calls_times_the_cheapest_costs():
    cfg = load(OVERRIDES)
    row = floor_row(cfg, 4, 100.0, {"views": 10.0, "metadata": 5.0}, 0.02, 1)
    assert row["compute_calls_per_step"] == 85.0
    cheapest = min(row["torch_mul_us"], row["torch_add_us"], row["torch_neg_us"])
    want = (85 * cheapest + 10 * row["torch_unsqueeze_us"]) / 1e3
    assert abs(row["eager_floor_ms"] - want) < 1e-12
    assert row["floor_over_kernel_time"] == row["eager_floor_ms"] / row["numpy_kernel_step_ms"]
