"""Attack windows drawn per episode (attack.timing=random) or fixed."""

from __future__ import annotations

from types import SimpleNamespace

import torch

from cps_bench.envs.draws import Draws, stream_seed
from cps_bench.envs.timing import AttackTiming

N = 300


def _cfg(**kw):
    base = dict(
        timing="random",
        start=0.5,
        end=0.7,
        onset_min=0.3,
        onset_max=0.6,
        duration_min=0.1,
        duration_max=0.25,
    )
    return SimpleNamespace(**{**base, **kw})


def test_random_windows_differ_and_lie_in_the_ranges():
    t = AttackTiming(_cfg(), n_steps=N, num_envs=512, draws=Draws(0))
    t.reset()
    k_a, k_b = t.k_a, t.k_b
    assert k_a.unique().numel() > 50 and (k_b - k_a).unique().numel() > 30
    assert int(k_a.min()) >= 90 and int(k_a.max()) <= 180  # onset 0.3-0.6 of 300
    d = k_b - k_a
    assert int(d.min()) >= 29 and int(d.max()) <= 76  # 0.1-0.25 of 300, +-1 for rounding
    assert int(k_b.max()) <= round(0.85 * N)
    # the spread covers the ranges: the windows cannot be read off the clock
    assert int(k_a.min()) <= 95 and int(k_a.max()) >= 175


def test_windows_by_hand_from_the_generator():
    g = Draws(7)
    t = AttackTiming(_cfg(), n_steps=N, num_envs=4, draws=g)
    ref = torch.Generator().manual_seed(stream_seed(7, "timing"))  # the stream of the timing
    u_on = torch.rand(4, generator=ref).double()
    u_du = torch.rand(4, generator=ref).double()
    t.reset()
    for i in range(4):
        onset = 0.3 + 0.3 * float(u_on[i])
        dur = 0.1 + 0.15 * float(u_du[i])
        assert int(t.k_a[i]) == round(onset * N)
        assert int(t.k_b[i]) == round((onset + dur) * N)


def test_reset_mask_keeps_running_episodes():
    t = AttackTiming(_cfg(), n_steps=N, num_envs=6, draws=Draws(1))
    t.reset()
    old_a, old_b = t.k_a.clone(), t.k_b.clone()
    mask = torch.tensor([True, False, True, False, False, True])
    t.reset(mask)
    assert torch.equal(t.k_a[~mask], old_a[~mask]) and torch.equal(t.k_b[~mask], old_b[~mask])
    assert not torch.equal(t.k_a[mask], old_a[mask])


def test_fixed_timing_is_the_paper_window_and_draws_nothing():
    g = Draws(3)
    t = AttackTiming(_cfg(timing="fixed"), n_steps=N, num_envs=5, draws=g)
    t.reset()
    assert g.get_state() == {}  # no draw: no stream was even made
    assert t.k_a.tolist() == [150] * 5 and t.k_b.tolist() == [210] * 5
    k = torch.tensor([149, 150, 209, 210, 0])
    assert t.window(k).tolist() == [False, True, True, False, False]


def test_window_per_episode():
    t = AttackTiming(_cfg(), n_steps=N, num_envs=3, draws=Draws(0))
    t.k_a, t.k_b = torch.tensor([10, 20, 30]), torch.tensor([15, 25, 35])
    assert t.window(torch.tensor([14, 14, 34])).tolist() == [True, False, True]
    assert set(dict(t.named_buffers())) == {"k_a", "k_b"}  # part of the env state
