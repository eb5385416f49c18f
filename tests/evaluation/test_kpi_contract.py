"""The KPI module's contract beyond the numbers: defaults, error messages, return types.

Mutation testing (docs/mutation.md) showed these parts unguarded: a changed default window
(5 s / 3 s), tolerance (0.1) or admissibility limit (0..4), a message naming the wrong
argument, or a float returned as an array passed every test. Each message is compared
whole: a user fixing a bad call reads exactly this line.
"""

from __future__ import annotations

import numpy as np
import pytest

from cps_bench.evaluation import kpi


def _msg(fn, *args, **kwargs) -> str:
    with pytest.raises(ValueError) as info:
        fn(*args, **kwargs)
    return str(info.value)


def _episode(n: int = 300, seed: int = 0):
    """A step response with an error burst in the middle and noise everywhere."""
    g = np.random.default_rng(seed)
    r = np.ones(n)
    k = np.arange(n)
    y = 1.0 - np.exp(-k / 15.0) + 0.01 * g.standard_normal(n)
    y[120:180] += 0.4
    t = k[180:] - 180  # after the attack: a decaying ripple in and out of tolerance
    y[180:] += 0.4 * np.exp(-t / 25.0) * np.cos(0.3 * t)
    u = 1.0 + 0.1 * g.standard_normal(n)
    return r, y, u


# ----------------------------------------------------------------------- defaults


def test_window_defaults_are_5_s_before_and_3_s_after():
    w = kpi.windows(300, 0.1, 0.4, 0.6)
    assert w == kpi.windows(300, 0.1, 0.4, 0.6, 5.0, 3.0)
    assert w.pre == (70, 120) and w.post == (210, 300)
    assert kpi.windows_at(300, 0.1, 120, 180) == w
    assert kpi.episode_windows(300, 0.1, start=0.4, end=0.6) == [w]  # one episode by default


def test_tolerance_and_limit_defaults():
    r, y, u = _episode()
    e = r - y
    w = kpi.windows(300, 0.1, 0.4, 0.6)
    assert kpi.rei(e, w) == kpi.rei(e, w, 0.1) != kpi.rei(e, w, 0.2)
    assert kpi.rei_rel(e, w) == kpi.rei_rel(e, w, 0.1) != kpi.rei_rel(e, w, 0.05)
    # after k_b = 180: 5 steps at 0.105, 12 in tolerance, one out, then in tolerance
    e_rec = np.zeros(300)
    e_rec[180:185], e_rec[185:197], e_rec[197] = 0.105, 0.05, 0.5
    assert kpi.recovery(e_rec, w, 0.1) == kpi.recovery(e_rec, w, 0.1, 0.1, 10) == (0.5, 1.0)
    assert kpi.recovery(e_rec, w, 0.1, 0.1, 40) == pytest.approx((1.8, 1.0))  # hold 40
    assert kpi.recovery(e_rec, w, 0.1, 0.11, 10) == (0.0, 1.0)  # 0.105 within 0.11
    y_high = y + 1.5
    assert kpi.mam(y_high) == kpi.mam(y_high, (0.0, 4.0)) != kpi.mam(y_high, (0.0, 5.0))
    assert kpi.mam_mean(y_high) == kpi.mam_mean(y_high, (0.0, 4.0))
    assert kpi.mam_mean(y_high) != kpi.mam_mean(y_high, (-1.0, 4.0))


def test_episode_kpis_defaults():
    r, y, u = _episode()
    base = kpi.episode_kpis(r, y, u, Ts=0.1, start=0.4, end=0.6)
    explicit = kpi.episode_kpis(
        r, y, u, Ts=0.1, start=0.4, end=0.6, pre_window=5.0, post_delay=3.0, e_tol=0.1,
        mam_limits=(0.0, 4.0),
    )  # fmt: skip
    assert base == explicit
    for change in (
        dict(pre_window=6.0),
        dict(post_delay=4.0),
        dict(e_tol=0.2),
        dict(mam_limits=(0.0, 3.0)),
    ):
        other = kpi.episode_kpis(r, y, u, Ts=0.1, start=0.4, end=0.6, **change)
        assert other != base, change
    assert list(base) == list(kpi.KPI_KEYS)
    assert all(isinstance(v, float) for v in base.values())


@pytest.mark.parametrize(
    "opts",
    [{}, dict(pre_window=2.0, post_delay=1.0, e_tol=0.2, mam_limits=(-1.0, 3.0))],
)
def test_episode_kpis_values_by_formula(opts):
    """Each KPI of one episode equals its function on the same error and options."""
    r, y, u = _episode()
    e = r - y
    tol = opts.get("e_tol", 0.1)
    lim = opts.get("mam_limits", (0.0, 4.0))
    w = kpi.windows(300, 0.1, 0.4, 0.6, opts.get("pre_window", 5.0), opts.get("post_delay", 3.0))
    out = kpi.episode_kpis(r, y, u, Ts=0.1, start=0.4, end=0.6, **opts)
    t_rec, rec = kpi.recovery(e, w, 0.1, tol)
    want = dict(
        mse=kpi.mse(e), iae=kpi.iae(e, 0.1), du=kpi.du(u), adc=kpi.adc(e, w),
        adc_ratio=kpi.adc_ratio(e, w), mam=kpi.mam(y, lim), mam_mean=kpi.mam_mean(y, lim),
        rei=kpi.rei(e, w, tol), rei_rel=kpi.rei_rel(e, w, tol), t_rec_s=t_rec, recovered=rec,
    )  # fmt: skip
    assert out == pytest.approx(want, rel=1e-12, abs=1e-15)
    assert 0 < out["adc_ratio"] < 1 and 0 < out["rei"] < 1 and out["mse"] > 0.01
    # the same through per-episode steps instead of fractions
    steps = kpi.episode_kpis(r, y, u, Ts=0.1, k_a=120, k_b=180, **opts)
    assert steps == pytest.approx(out, rel=1e-12, abs=1e-15)


def test_episode_windows_passes_every_option():
    w = kpi.windows(300, 0.1, 0.4, 0.6, 2.0, 1.0)
    assert w.pre == (100, 120) and w.post == (190, 300)
    opts = dict(pre_window=2.0, post_delay=1.0)
    assert kpi.episode_windows(300, 0.1, start=0.4, end=0.6, n_episodes=2, **opts) == [w, w]
    assert kpi.episode_windows(300, 0.1, k_a=120, k_b=180, n_episodes=3, **opts) == [w] * 3
    two = kpi.episode_windows(300, 0.1, k_a=[120, 130], k_b=[180, 180], n_episodes=2, **opts)
    assert [x.pre for x in two] == [(100, 120), (110, 130)]
    # fractions and steps never mix, even half given
    for kwargs in (
        dict(start=0.4, k_a=120, k_b=180),
        dict(end=0.6, k_a=120, k_b=180),
        dict(start=0.4, end=0.6, k_a=120),
        dict(start=0.4, end=0.6, k_b=180),
        dict(k_a=120),
    ):
        with pytest.raises(ValueError, match="^give either"):
            kpi.episode_windows(300, 0.1, n_episodes=2, **kwargs)
    with pytest.raises(ValueError, match="one per episode"):
        kpi.episode_windows(300, 0.1, k_a=[120, 121], k_b=180, n_episodes=3)


def test_one_dimensional_inputs_give_floats_two_dimensional_arrays():
    r, y, u = _episode()
    e = r - y
    w = kpi.windows(300, 0.1, 0.4, 0.6)
    one = [kpi.mse(e), kpi.iae(e, 0.1), kpi.du(u), kpi.adc(e, w), kpi.rei(e, w), kpi.mam(y)]
    assert all(type(v) is float for v in one)
    e2 = np.stack([e, 2 * e])
    two = kpi.mse(e2)
    assert isinstance(two, np.ndarray) and two.shape == (2,) and two.dtype == np.float64
    assert two[1] == pytest.approx(4 * two[0])
    # integer input is computed in float64 (no integer division or overflow)
    assert kpi.mse(np.array([1, 2, 3])) == pytest.approx(14 / 3)
    assert kpi.du(np.array([0, 3])) == 9.0


# ----------------------------------------------------------------------- messages


def test_window_messages():
    assert _msg(kpi.windows, 300, 0.1, 0.6, 0.4) == (
        "need 0 <= start < end <= 1 (fractions of the episode), got start=0.6, end=0.4"
    )
    assert _msg(kpi.windows, 0, 0.1, 0.4, 0.6) == "n_steps must be a positive integer, got 0"
    assert _msg(kpi.windows, 10, 0.5, 0.41, 0.44) == (
        "empty attack window [k_a=4, k_b=4) for N=10, start=0.41, end=0.44"
    )
    assert _msg(kpi.windows_at, 2.5, 0.1, 1, 2) == "n_steps must be a positive integer, got 2.5"
    assert _msg(kpi.windows_at, 300, 0.0, 120, 180) == "Ts must be > 0, got 0.0"
    assert _msg(kpi.windows_at, 300, 0.1, 120, 180, 0.0) == "pre_window must be > 0 s, got 0.0"
    assert _msg(kpi.windows_at, 300, 0.1, 120, 180, 5.0, -1.0) == (
        "post_delay must be >= 0 s, got -1.0"
    )
    assert _msg(kpi.windows_at, 300, 0.1, 180, 120) == (
        "need integers 0 <= k_a < k_b <= N=300, got k_a=180, k_b=120"
    )
    assert _msg(kpi.windows_at, 300, 0.1, 0, 120) == (
        "empty pre-attack window [0, 0): the attack starts at step 0 "
        "(pre_window=5.0 s, Ts=0.1 s); start the attack later"
    )
    assert _msg(kpi.windows_at, 300, 0.1, 120, 290) == (
        "empty post-attack window [320, 300): the attack ends at step 290 and "
        "post_delay=3.0 s = 30 steps (Ts=0.1 s); end the attack earlier or lengthen the episode"
    )


def test_kpi_messages():
    assert _msg(kpi.mse, np.zeros((2, 2, 2))) == "e must have shape [N] or [E, N], got (2, 2, 2)"
    assert _msg(kpi.iae, np.zeros(0), 0.1) == "e has no steps (shape (0,))"
    assert _msg(kpi.du, np.zeros(1)) == "du needs at least 2 steps, got shape (1,)"
    assert _msg(kpi.du, np.zeros((1, 1, 1))) == "u must have shape [N] or [E, N], got (1, 1, 1)"
    assert _msg(kpi.mam, np.zeros(3), (1.0, 1.0)) == "mam limits need P_max > P_min, got (1.0, 1.0)"
    assert _msg(kpi.mam, np.zeros((1, 1, 3))) == "y must have shape [N] or [E, N], got (1, 1, 3)"
    w = kpi.windows(20, 0.5, 0.4, 0.6, 2.0, 1.0)
    assert _msg(kpi.adc, np.zeros(10), w) == ("e has 10 steps but the windows were built for N=20")
    assert _msg(kpi.rei, np.zeros(20), w, 0.0) == "e_tol must be > 0, got 0.0"
    assert _msg(kpi.recovery, np.zeros(20), w, 0.5, 0.1, 0) == (
        "hold must be a positive integer, got 0"
    )
    assert _msg(kpi.episode_windows, 40, 0.5) == (
        "give either start and end (fractions) or k_a and k_b (steps)"
    )
    assert _msg(kpi.episode_windows, 40, 0.5, k_a=[1, 2, 3], k_b=20, n_episodes=2) == (
        "k_a, k_b need shape [2] (one per episode), got (3,)"
    )


def test_episode_kpis_messages():
    r, y, u = _episode(40)
    kw = dict(Ts=0.5, start=0.25, end=0.5, pre_window=2.0, post_delay=1.0)
    for name, args in (
        ("r", (np.zeros((1, 1, 40)), y, u)),
        ("y", (r, np.zeros((1, 1, 40)), u)),
        ("u", (r, y, np.zeros((1, 1, 40)))),
    ):
        assert _msg(kpi.episode_kpis, *args, **kw) == (
            f"{name} must have shape [N] or [E, N], got (1, 1, 40)"
        )
    assert _msg(kpi.episode_kpis, np.zeros((2, 40)), np.zeros((3, 40)), u, **kw) == (
        "r (2, 40) and y (3, 40) do not broadcast"
    )
    assert _msg(kpi.episode_kpis, r, y, np.zeros((2, 40)), **kw) == (
        "u has shape (2, 40), expected (1, 40) like y"
    )


def test_two_dimensional_input_is_per_episode():
    """Every KPI of a [2, N] stack equals the KPI of each row: no reduction over episodes."""
    r, y0, u0 = _episode(seed=0)
    _, y1, u1 = _episode(seed=1)
    y1 = y1 * 0.8 + 0.3
    e = np.stack([r - y0, r - y1])
    y, u = np.stack([y0, y1]), np.stack([u0, u1 * 2])
    w = kpi.windows(300, 0.1, 0.4, 0.6)
    for name, fn, x in (
        ("mse", kpi.mse, e),
        ("iae", lambda a: kpi.iae(a, 0.1), e),
        ("du", kpi.du, u),
        ("adc", lambda a: kpi.adc(a, w), e),
        ("adc_ratio", lambda a: kpi.adc_ratio(a, w), e),
        ("mam", kpi.mam, y + 1.5),
        ("mam_mean", kpi.mam_mean, y + 1.5),
        ("rei", lambda a: kpi.rei(a, w), e),
        ("rei_rel", lambda a: kpi.rei_rel(a, w), e),
        ("t_rec", lambda a: kpi.recovery(a, w, 0.1, 0.02)[0], e),
    ):
        both = fn(x)
        rows = [fn(x[0]), fn(x[1])]
        assert np.shape(both) == (2,), name
        np.testing.assert_allclose(both, rows, rtol=1e-12, err_msg=name)
        if name != "adc":  # adc saturates at 0 for both rows here
            assert rows[0] != rows[1], name


def test_admissibility_is_clipped_to_the_unit_interval():
    """Below P_min the margin is 1 (not more), above P_max it is 0 (not less)."""
    assert kpi.mam_mean(np.full(5, -2.0)) == 1.0  # (4 - (-2)) / 4 = 1.5 -> 1
    assert kpi.mam_mean(np.array([-2.0, 2.0])) == 0.75  # (1 + 0.5) / 2
    assert kpi.mam(np.array([1.0, 6.0])) == 0.0
    assert kpi.mam_mean(np.array([6.0, 2.0])) == 0.25


def test_windowed_kpi_messages_name_the_error():
    w = kpi.windows(20, 0.5, 0.4, 0.6, 2.0, 1.0)
    for fn in (kpi.adc, kpi.adc_ratio, kpi.rei, kpi.rei_rel):
        assert _msg(fn, np.zeros((1, 1, 20)), w) == (
            "e must have shape [N] or [E, N], got (1, 1, 20)"
        )
    assert _msg(kpi.recovery, np.zeros((1, 1, 20)), w, 0.5) == (
        "e must have shape [N] or [E, N], got (1, 1, 20)"
    )
