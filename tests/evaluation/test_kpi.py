"""KPIs against hand-computed values (expected numbers are written out, not recomputed)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cps_bench.evaluation import kpi
from cps_bench.evaluation.kpi import Windows

# Layout A: N=20, Ts=0.5, attack 0.4..0.6, pre 2 s, post delay 1 s
#   k_a=8, k_b=12, pre=[4, 8), post=[14, 20)
WA = dict(n_steps=20, Ts=0.5, start=0.4, end=0.6, pre_window=2.0, post_delay=1.0)
# Layout B: N=40, Ts=0.5, attack 0.25..0.5, pre 2 s, post delay 1 s
#   k_a=10, k_b=20, pre=[6, 10), post=[22, 40)
WB = dict(n_steps=40, Ts=0.5, start=0.25, end=0.5, pre_window=2.0, post_delay=1.0)


# ----------------------------------------------------------------------------- windows


def test_windows_layouts():
    assert kpi.windows(**WA) == Windows(k_a=8, k_b=12, pre=(4, 8), post=(14, 20))
    assert kpi.windows(**WB) == Windows(k_a=10, k_b=20, pre=(6, 10), post=(22, 40))
    # defaults: pre_window=5 s -> 100 steps, post_delay=3 s -> 60 steps
    w = kpi.windows(1000, 0.05, 0.3, 0.5)
    assert w == Windows(k_a=300, k_b=500, pre=(200, 300), post=(560, 1000))
    assert w.n_steps == 1000


def test_windows_pre_clipped_at_zero():
    # k_a = 20, pre_window = 5 s = 50 steps -> clipped to 0
    assert kpi.windows(100, 0.1, 0.2, 0.5).pre == (0, 20)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(WA, start=0.0), "pre-attack"),  # k_a = 0: nothing before the attack
        (dict(WA, start=0.6, end=0.4), "start < end"),  # inverted
        (dict(WA, start=0.5, end=0.5), "start < end"),
        (dict(n_steps=10, Ts=0.5, start=0.41, end=0.44), "attack window"),  # both round to 4
        (dict(WA, end=0.95), "post-attack"),  # k_b=19, post starts at 21 >= N
        (dict(WA, end=1.0), "post-attack"),
        (dict(WA, Ts=0.0), "Ts"),
        (dict(WA, n_steps=0), "n_steps"),
        (dict(WA, end=1.5), "start < end"),
        (dict(WA, pre_window=0.0), "pre_window"),
        (dict(WA, post_delay=-1.0), "post_delay"),
    ],
)
def test_windows_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        kpi.windows(**kwargs)


def test_windows_length_mismatch():
    w = kpi.windows(**WA)
    with pytest.raises(ValueError, match="N=20"):
        kpi.adc(np.zeros(21), w)


# ----------------------------------------------------------------------------- basic KPIs


def test_mse_iae_du_single_episode():
    e = np.array([1.0, -2.0, 3.0, 0.0])
    assert kpi.mse(e) == pytest.approx(3.5)  # (1 + 4 + 9 + 0) / 4
    assert kpi.iae(e, 0.1) == pytest.approx(0.6)  # (1 + 2 + 3) * 0.1
    assert kpi.du(np.array([0.0, 1.0, 3.0, 3.0])) == pytest.approx(5.0 / 3.0)  # (1+4+0)/3
    assert isinstance(kpi.mse(e), float)


def test_mse_iae_du_vectorised():
    e = np.array([[1.0, 1.0], [2.0, 0.0]])
    np.testing.assert_allclose(kpi.mse(e), [1.0, 2.0])
    np.testing.assert_allclose(kpi.iae(e, 0.5), [1.0, 1.0])
    np.testing.assert_allclose(kpi.du(np.array([[0.0, 2.0, 2.0], [1.0, 1.0, 0.0]])), [2.0, 0.5])
    assert kpi.mse(e).shape == (2,)


def test_du_needs_two_steps():
    with pytest.raises(ValueError):
        kpi.du(np.array([1.0]))


# ----------------------------------------------------------------------------- ADC


def _pre_post(pre_val: float, post_val: float) -> np.ndarray:
    """Layout A error: pre window [4, 8) = pre_val, post [14, 20) = post_val, junk elsewhere."""
    e = np.full(20, 7.0)  # outside the windows: must be ignored
    e[4:8] = pre_val
    e[14:20] = post_val
    return e


def test_adc_and_ratio():
    w = kpi.windows(**WA)
    e = _pre_post(0.1, 0.05)  # MSE_pre = 0.01, MSE_post = 0.0025
    assert kpi.adc(e, w) == pytest.approx(0.75)  # 1 - 0.25
    assert kpi.adc_ratio(e, w) == pytest.approx(1.0)  # 4 clipped to 1
    e = _pre_post(0.1, 0.2)  # MSE_post = 0.04
    assert kpi.adc(e, w) == pytest.approx(0.0)  # 1 - 4 clipped to 0
    assert kpi.adc_ratio(e, w) == pytest.approx(0.25)


def test_adc_eps_guard_pre_zero():
    w = kpi.windows(**WA)
    # MSE_pre = 0, MSE_post = 1e-10 -> 1 - 1e-10 / 1e-8 = 0.99
    e = _pre_post(0.0, 1e-5)
    assert kpi.adc(e, w) == pytest.approx(0.99)
    assert kpi.adc_ratio(e, w) == pytest.approx(0.0)
    # MSE_pre = 0, MSE_post = 0.01 -> huge ratio clipped to 0; no inf / nan
    e = _pre_post(0.0, 0.1)
    assert kpi.adc(e, w) == 0.0
    assert kpi.adc_ratio(e, w) == 0.0
    # both zero: adc = 1 - 0 = 1, adc_ratio = 0 / eps = 0 (literal formulas)
    e = _pre_post(0.0, 0.0)
    assert kpi.adc(e, w) == 1.0
    assert kpi.adc_ratio(e, w) == 0.0


def test_adc_vectorised():
    w = kpi.windows(**WA)
    e = np.stack([_pre_post(0.1, 0.05), _pre_post(0.1, 0.2)])
    np.testing.assert_allclose(kpi.adc(e, w), [0.75, 0.0])
    np.testing.assert_allclose(kpi.adc_ratio(e, w), [1.0, 0.25])


# ----------------------------------------------------------------------------- MAM


def test_mam_inside_limits():
    y = np.array([1.0, 2.0, 3.0])  # margins 3/4, 2/4, 1/4
    assert kpi.mam(y) == pytest.approx(0.25)
    assert kpi.mam_mean(y) == pytest.approx(0.5)
    assert kpi.mam(y, (1.0, 3.0)) == pytest.approx(0.0)  # y=3 at P_max
    assert kpi.mam(np.array([2.0]), (1.0, 3.0)) == pytest.approx(0.5)


def test_mam_full_margin():
    assert kpi.mam(np.zeros(5)) == 1.0  # at P_min all the time
    assert kpi.mam_mean(np.zeros(5)) == 1.0
    assert kpi.mam(np.array([-1.0, 0.0])) == 1.0  # below P_min: clipped to 1


def test_mam_beyond_limit_clips_to_zero():
    y = np.array([5.0, 2.0])  # (4-5)/4 = -0.25 -> 0; (4-2)/4 = 0.5
    assert kpi.mam(y) == 0.0
    assert kpi.mam_mean(y) == pytest.approx(0.25)


def test_mam_vectorised_and_bad_limits():
    y = np.array([[1.0, 2.0, 3.0], [0.0, 0.0, 4.0]])
    np.testing.assert_allclose(kpi.mam(y), [0.25, 0.0])
    np.testing.assert_allclose(kpi.mam_mean(y), [0.5, 2.0 / 3.0])
    with pytest.raises(ValueError, match="P_max > P_min"):
        kpi.mam(y, (4.0, 4.0))


# ----------------------------------------------------------------------------- REI


def test_rei_rel():
    w = kpi.windows(**WA)  # pre [4, 8), from attack start [8, 20): 12 steps
    e = np.zeros(20)
    e[:4] = 5.0  # before the pre window: ignored
    e[8:14] = 0.1 * math.log(2.0)  # Q = 0.5 on 6 of 12 steps, Q = 1 on the rest
    assert kpi.rei_rel(e, w, 0.1) == pytest.approx(0.75)
    # better after than before -> ratio 2, clipped to 1
    e = np.zeros(20)
    e[4:8] = 0.1 * math.log(2.0)
    assert kpi.rei_rel(e, w, 0.1) == pytest.approx(1.0)
    # e_tol scales Q: e = 0.2 ln 2 with e_tol = 0.2 gives Q = 0.5 as well
    e = np.zeros(20)
    e[8:14] = 0.2 * math.log(2.0)
    assert kpi.rei_rel(e, w, 0.2) == pytest.approx(0.75)


def test_rei_rel_eps_guard():
    w = kpi.windows(**WA)
    e = np.full(20, 1e4)  # Q underflows to 0 everywhere: 0 / eps = 0, no nan
    assert kpi.rei_rel(e, w, 0.1) == 0.0
    assert kpi.rei(e, w, 0.1) == 0.0


def test_rei_absolute():
    w = kpi.windows(**WA)  # from the attack start: [8, 20), 12 steps
    e = np.zeros(20)
    e[:8] = 5.0  # before the attack: ignored by rei (not by rei_rel)
    e[8:14] = 0.1 * math.log(2.0)  # Q = 0.5 on 6 of 12 steps, 1 on the rest
    assert kpi.rei(e, w, 0.1) == pytest.approx(0.75)
    e = np.zeros(20)
    e[4:8] = 0.1 * math.log(2.0)  # a worse pre window does not lift rei above 1 ...
    assert kpi.rei(e, w, 0.1) == pytest.approx(1.0)
    e[8:] = 0.1 * math.log(4.0)  # ... and Q = 1/4 from the attack on is 1/4, whatever before
    assert kpi.rei(e, w, 0.1) == pytest.approx(0.25)


def test_rei_bad_everywhere_low_good_and_recovering_high():
    w = kpi.windows(**WB)  # N = 40, k_a = 10, k_b = 20, pre [6, 10)
    # tracks badly everywhere: |e| = 0.3 at every step -> Q = e^-3 everywhere
    bad = np.full(40, 0.3)
    assert kpi.rei(bad, w, 0.1) == pytest.approx(math.exp(-3.0))  # 0.0498
    assert kpi.rei_rel(bad, w, 0.1) == pytest.approx(1.0)  # the ratio calls it perfect
    # tracks well, hit during the attack (|e| = 0.3 on [10, 20)), recovers at once after
    good = np.zeros(40)
    good[10:20] = 0.3
    # rei = (10 e^-3 + 20) / 30 = 0.6833
    assert kpi.rei(good, w, 0.1) == pytest.approx((10 * math.exp(-3.0) + 20) / 30)
    assert kpi.rei_rel(good, w, 0.1) == pytest.approx((10 * math.exp(-3.0) + 20) / 30)
    assert kpi.rei(good, w, 0.1) > 13 * kpi.rei(bad, w, 0.1)
    with pytest.raises(ValueError, match="e_tol"):
        kpi.rei(good, w, 0.0)


# ----------------------------------------------------------------------------- recovery


def _rec(e):
    w = kpi.windows(**WB)  # k_b = 20, N = 40, Ts = 0.5
    return kpi.recovery(e, w, 0.5, 0.1)


def test_recovery_immediate():
    e = np.ones(40)
    e[20:] = 0.0
    assert _rec(e) == (0.0, 1.0)


def test_recovery_after_five_steps():
    e = np.ones(40)
    e[25:] = 0.05
    assert _rec(e) == (2.5, 1.0)  # k* = 25


def test_recovery_blip_restarts_hold_and_uses_last_possible_start():
    e = np.zeros(40)
    e[29] = 1.0  # every 10-step window starting in 20..29 contains the blip
    assert _rec(e) == (5.0, 1.0)  # k* = 30, window 30..39 is the last one inside


def test_recovery_tolerance_inclusive():
    e = np.ones(40)
    e[20:] = 0.1  # |e| <= e_tol counts
    assert _rec(e) == (0.0, 1.0)


def test_recovery_never():
    assert _rec(np.ones(40)) == (10.0, 0.0)  # (N - k_b) Ts
    e = np.ones(40)
    e[31:] = 0.0  # only 9 good steps left: hold cannot complete inside the episode
    assert _rec(e) == (10.0, 0.0)
    e = np.zeros(40)
    e[25] = np.nan  # nan is never in tolerance: starts 20..25 fail
    assert _rec(e) == (3.0, 1.0)  # k* = 26


def test_recovery_hold_and_vectorised():
    w = kpi.windows(**WB)
    e = np.ones((3, 40))
    e[0, 20:] = 0.0
    e[1, 25:] = 0.0
    t, rec = kpi.recovery(e, w, 0.5, 0.1)
    np.testing.assert_allclose(t, [0.0, 2.5, 10.0])
    np.testing.assert_allclose(rec, [1.0, 1.0, 0.0])
    e = np.ones(40)
    e[39] = 0.0  # with hold=1 the last step alone suffices: k* = 39
    assert kpi.recovery(e, w, 0.5, 0.1, hold=1) == (9.5, 1.0)
    with pytest.raises(ValueError):
        kpi.recovery(e, w, 0.5, 0.1, hold=0)


# ----------------------------------------------------------------------------- episode_kpis


def test_episode_kpis_two_episodes():
    n = 40
    r = np.ones(n)  # 1-D reference broadcast over episodes
    y = np.ones((2, n))
    y[1, 20:] = 3.0  # episode 2: e = -2 from the attack end on, never recovers
    u = np.zeros((2, n))
    u[1] = np.arange(n)  # du = 1
    out = kpi.episode_kpis(
        r, y, u, Ts=0.5, start=0.25, end=0.5, pre_window=2.0, post_delay=1.0, e_tol=0.1
    )
    assert tuple(out) == kpi.KPI_KEYS
    assert all(isinstance(v, float) for v in out.values())
    # episode 1 (perfect): mse 0, iae 0, du 0, adc 1, adc_ratio 0, mam 0.75, mam_mean 0.75,
    #   rei 1, rei_rel 1, t_rec 0, recovered 1
    # episode 2: mse 20*4/40 = 2, iae 20*2*0.5 = 20, du 1, adc 0, adc_ratio 0, mam 0.25,
    #   mam_mean (20*0.75 + 20*0.25)/40 = 0.5, rei = rei_rel (pre quality 1) = (10 + 20 e^-20)/30,
    #   t_rec 10, recovered 0
    rei2 = (10.0 + 20.0 * math.exp(-20.0)) / 30.0
    expected = {
        "mse": 1.0,
        "iae": 10.0,
        "du": 0.5,
        "adc": 0.5,
        "adc_ratio": 0.0,
        "mam": 0.5,
        "mam_mean": 0.625,
        "rei": (1.0 + rei2) / 2.0,
        "rei_rel": (1.0 + rei2) / 2.0,
        "t_rec_s": 5.0,
        "recovered": 0.5,
    }
    for k, v in expected.items():
        assert out[k] == pytest.approx(v, abs=1e-12), k


def test_episode_kpis_single_episode_and_shape_errors():
    n = 40
    out = kpi.episode_kpis(np.ones(n), np.ones(n), np.zeros(n), Ts=0.5, start=0.25, end=0.5)
    # defaults pre_window=5 s -> pre [0, 10); post_delay 3 s -> post [26, 40)
    assert out["mse"] == 0.0 and out["recovered"] == 1.0 and out["mam"] == 0.75
    with pytest.raises(ValueError):
        kpi.episode_kpis(np.ones(n), np.ones((2, n)), np.zeros((3, n)), Ts=0.5, start=0.25, end=0.5)


def test_constants():
    assert kpi.KPI_KEYS == (
        "mse",
        "iae",
        "du",
        "adc",
        "adc_ratio",
        "mam",
        "mam_mean",
        "rei",
        "rei_rel",
        "t_rec_s",
        "recovered",
    )
    assert len(kpi.RADAR_KPIS) == 9
    for k in (*kpi.KPI_KEYS, *kpi.RADAR_KPIS):
        assert kpi.KPI_DIRECTION[k] in ("min", "max")
    assert kpi.KPI_DIRECTION["t_rec_s"] == "min" and kpi.KPI_DIRECTION["rei"] == "max"
    assert kpi.KPI_DIRECTION["cpu_pct"] == "min"


# ----------------------------------------------------------------------------- per-episode windows


def test_windows_at_and_properties():
    w = kpi.windows_at(40, 0.5, 10, 20, pre_window=2.0, post_delay=1.0)
    assert w == kpi.windows(**WB)
    assert w.attack == (10, 20) and w.recovery == (20, 40)
    for k_a, k_b, match in ((20, 10, "k_a < k_b"), (10, 41, "k_a < k_b"), (2.5, 20, "integers")):
        with pytest.raises(ValueError, match=match):
            kpi.windows_at(40, 0.5, k_a, k_b)


def test_episode_kpis_per_episode_windows_by_hand():
    """Three episodes with their own windows; every windowed KPI uses its episode's window."""
    n, Ts = 40, 0.5  # pre_window 2 s = 4 steps, post_delay 1 s = 2 steps
    k_a, k_b = np.array([8, 12, 20]), np.array([12, 20, 26])
    r = np.zeros((3, n))
    y = np.zeros((3, n))
    for i in range(3):  # e = -0.3 exactly inside the episode's own attack window
        y[i, k_a[i] : k_b[i]] = 0.3
    u = np.zeros((3, n))
    out = kpi.episode_kpis(
        r, y, u, Ts=Ts, k_a=k_a, k_b=k_b, pre_window=2.0, post_delay=1.0, e_tol=0.1
    )
    q = math.exp(-3.0)
    # rei_i = ((k_b - k_a) q + (N - k_b)) / (N - k_a): (4q + 28)/32, (8q + 20)/28, (6q + 14)/20
    rei = [(4 * q + 28) / 32, (8 * q + 20) / 28, (6 * q + 14) / 20]
    assert out["rei"] == pytest.approx(np.mean(rei), abs=1e-12)
    assert out["rei_rel"] == pytest.approx(np.mean(rei), abs=1e-12)  # pre quality 1
    # every episode is back in tolerance at its own k_b: t_rec 0, recovered 1
    assert out["t_rec_s"] == 0.0 and out["recovered"] == 1.0
    # mse (4 + 8 + 6) * 0.09 / 40 / 3
    assert out["mse"] == pytest.approx(18 * 0.09 / 120)
    # one common window [8, 12) would see episode 2 and 3 as not recovering in time
    fixed = kpi.episode_kpis(r, y, u, Ts=Ts, start=0.2, end=0.3, pre_window=2.0, post_delay=1.0)
    # (ep 2 holds in tolerance from 20 = k_b + 8, ep 3 from 26 = k_b + 14)
    assert fixed["t_rec_s"] == pytest.approx((0 + 8 + 14) * Ts / 3)
    # literal adc: own windows see post = 0 -> 1; the common post [14, 40) sees ep 2 and 3's attack
    assert out["adc"] == 1.0 and fixed["adc"] == pytest.approx(1 / 3)


def test_episode_windows_arguments():
    ws = kpi.episode_windows(40, 0.5, k_a=[10, 12], k_b=20, n_episodes=2)
    assert [w.attack for w in ws] == [(10, 20), (12, 20)]
    assert (
        kpi.episode_windows(40, 0.5, start=0.25, end=0.5, n_episodes=3)
        == [kpi.windows(40, 0.5, 0.25, 0.5)] * 3
    )
    for kwargs in (dict(), dict(start=0.25, end=0.5, k_a=1, k_b=2), dict(start=0.25)):
        with pytest.raises(ValueError, match="either"):
            kpi.episode_windows(40, 0.5, n_episodes=2, **kwargs)
    with pytest.raises(ValueError, match="one per episode"):
        kpi.episode_windows(40, 0.5, k_a=[10, 11, 12], k_b=[20, 21, 22], n_episodes=2)
