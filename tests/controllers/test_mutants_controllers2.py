"""The action map works in the dtype of its environment (float64 runs stay float64-exact)."""

from __future__ import annotations

import math

import pytest
import torch

from cps_bench.controllers.action_modes import ActionMap


@pytest.mark.parametrize("mode", ["residual", "log_increment"])
def test_action_map_in_float64_is_exact_for_a_scale_that_is_no_float32_number(mode):
    """``θ = θ_0 exp(c a)`` with ``c = 0.3`` in float64 (float32's 0.3 is off by 1.2e-8)."""
    init = torch.tensor([2.0, 0.5], dtype=torch.float64)
    low = torch.tensor([1e-3, 1e-3], dtype=torch.float64)
    high = torch.tensor([100.0, 100.0], dtype=torch.float64)
    m = ActionMap(
        mode, init, low, high, action_scale=[1.0], driven=[1], residual_scale=[0.3], num_envs=2
    )
    a = torch.tensor([[1.0], [-2.0]], dtype=torch.float64)
    out = m.apply(init.expand(2, 2), a)
    assert out.dtype == torch.float64
    want = torch.tensor(
        [[2.0, 0.5 * math.exp(0.3 * 1.0)], [2.0, 0.5 * math.exp(0.3 * -2.0)]], dtype=torch.float64
    )
    torch.testing.assert_close(out, want, rtol=1e-15, atol=0.0)
