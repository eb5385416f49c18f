"""The residual detector: zero residual on the nominal loop, CUSUM delay by hand, response."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from cps_bench.config.schema import load
from cps_bench.controllers.assembly import make_env
from cps_bench.envs.detector import Detector, model_error_bound
from cps_bench.evaluation.detection import offline_alarms, record

NOMINAL = [
    "channel=ideal",
    "plant.tau_std=0.0",
    "controller=pid",
    "disturbance=none",  # the nominal loop: no load, the paper's reference step
    "episode.reference=paper",
]


def _rollout(env, steps):
    zeros = torch.zeros(env.action_spec.shape, dtype=env.action_spec.dtype)

    def policy(td):
        return td.set("action", zeros)

    return env.rollout(steps, policy, break_when_any_done=False)


@pytest.mark.parametrize("kind", ["chi2", "cusum"])
def test_specs(kind):
    cfg = load([f"detector={kind}", "detector.response=model", "attack=fdi"])
    env = make_env(cfg, 4, detector={"threshold": 5.0, "sigma": 0.01})
    check_env_specs(env)


def test_model_error_bound_by_hand():
    p = load([]).plant  # Ts 0.1, tau 2 +- 0.5
    mismatch = 0.1 / 1.5 - 0.1 / 2.0  # the faster end of the range is the worse one
    assert model_error_bound(p) == pytest.approx(mismatch)
    assert model_error_bound(p, 2) == pytest.approx(mismatch + 2 * 0.1 / 1.5)


@pytest.mark.parametrize("kind", ["chi2", "cusum"])
def test_nominal_noiseless_loop_has_zero_residual_and_no_alarm(kind):
    cfg = load([*NOMINAL, f"detector={kind}", "attack=none"])
    env = make_env(cfg, 3, dtype=torch.float64, detector={"threshold": 1.0, "sigma": 0.01})
    td = _rollout(env, cfg.episode.steps)
    res = td["next", "detector", "residual"]
    y = td["next", "plant", "y"]
    assert float(y.max()) > 1.9  # the loop did move (reference steps 1 -> 2)
    assert float(res.abs().max()) < 1e-12
    assert not bool(td["next", "detector", "alarm"].any())
    assert float(td["next", "detector", "stat"].max()) < 1e-9


def test_step_bias_raises_cusum_alarm_at_the_step_computed_by_hand():
    bias, sigma, h, nu, L = 0.04, 0.01, 8.0, 0.25, 0.5
    cfg = load(
        [*NOMINAL, "detector=cusum", "attack=fdi", f"attack.bias={bias}", "attack.timing=fixed"]
        + [f"detector.drift={nu}", f"detector.gain={L}"]
    )
    env = make_env(cfg, 2, dtype=torch.float64, detector={"threshold": h, "sigma": sigma})
    td = _rollout(env, cfg.episode.steps)
    # the attack window of episode 0, from the ground-truth flag (timing may be drawn)
    flag = td["next", "attack", "active"][0].numpy()
    k_a = int(np.flatnonzero(flag)[0]) + 1  # "next" holds step k + 1
    a = 1.0 - cfg.plant.Ts / cfg.plant.tau_mean
    # exact model: rho_0 = b, then rho_{n+1} = a (1 - L) rho_n + (1 - a) b (the observer
    # keeps pulling the estimate towards the biased measurement); CUSUM g_n = sum (z - nu)
    rho, g, n_alarm, expect = bias, 0.0, None, []
    for n in range(40):
        expect.append(rho)
        g = max(0.0, g + rho / sigma - nu)
        if g > h and n_alarm is None:
            n_alarm = n
            break
        rho = a * (1 - L) * rho + (1 - a) * bias
    assert n_alarm is not None and 3 <= n_alarm <= 20  # a delay of several steps
    res = td["next", "detector", "residual"][0].numpy()
    k = np.arange(len(res)) + 1  # "next" holds step k+1
    got = res[(k >= k_a) & (k <= k_a + n_alarm)]
    np.testing.assert_allclose(got, expect, rtol=1e-9, atol=1e-12)
    alarm = td["next", "detector", "alarm"][0].numpy()
    first = int(k[np.flatnonzero(alarm)[0]])
    assert first == k_a + n_alarm


def _detector(env) -> Detector:
    return next(t for t in env.transform if isinstance(t, Detector))


def test_forced_alarm_controller_reads_the_open_loop_model_prediction():
    """With the alarm on, y_meas (what the controller reads) is p = a x + b sat(u_prev)."""
    cfg = load(["detector=cusum", "detector.response=model", "detector.hold=100000", "attack=fdi"])
    env = make_env(cfg, 4, dtype=torch.float64, detector={"threshold": 5.0, "sigma": 0.01})
    det = _detector(env)
    p = cfg.plant
    a, b = 1.0 - p.Ts / p.tau_mean, p.Ts * p.K / p.tau_mean
    td = env.reset()
    det.st = {"alarm": torch.ones(4, dtype=torch.bool)}  # force the alarm on
    x = td["detector", "y_hat"].clone()
    zeros = torch.zeros(env.action_spec.shape, dtype=torch.float64)
    for _ in range(120):
        td = env.step(td.set("action", zeros))
        nxt = td["next"]
        u = nxt["plant", "u"]  # the input that entered the plant (no actuator attack)
        x = a * x + b * u
        torch.testing.assert_close(nxt["y_meas"], x, rtol=0, atol=1e-12)
        assert bool(nxt["detector", "alarm"].all())
        td = nxt
    # the raw measurement is kept and differs (noise, lossy channel, FDI window)
    assert float((td["detector", "y_raw"] - td["y_meas"]).abs().max()) > 1e-3


def test_response_none_changes_nothing():
    base = load(["attack=fdi", "controller=mpc"])
    det = load(["attack=fdi", "controller=mpc", "detector=cusum", "detector.response=none"])
    t0 = _rollout(make_env(base, 4, seed=3), 300)
    t1 = _rollout(make_env(det, 4, seed=3, detector={"threshold": 5.0, "sigma": 0.01}), 300)
    assert bool(t1["next", "detector", "alarm"].any())  # the detector did alarm
    for key in (
        ("next", "plant", "y"),
        ("next", "y_meas"),
        ("next", "plant", "u"),
        ("next", "reward"),
    ):
        torch.testing.assert_close(t1[key], t0[key], rtol=0, atol=0)


def test_offline_replay_reproduces_the_alarms_of_the_run():
    cfg = load(["attack=drift", "detector=cusum", "controller=pid"])
    cfg.detector.threshold, cfg.detector.sigma = 4.0, 0.01
    for response in ("none", "model"):
        cfg.detector.response = response
        rec = record(cfg, 8, seed=5, attack="drift")
        d = cfg.detector
        again = offline_alarms(
            "cusum", rec["z"], np.array([d.threshold]), drift=d.drift, window=d.window,
            hold=d.hold, clear=d.clear,
        )[0]  # fmt: skip
        assert rec["alarm"].any()
        np.testing.assert_array_equal(again, rec["alarm"])


def test_threshold_must_be_calibrated():
    cfg = load(["detector=chi2"])
    with pytest.raises(ValueError, match="detector.threshold=0.0"):
        make_env(cfg, 2)
    assert math.isfinite(model_error_bound(cfg.plant))


def test_detector_state_is_in_the_state_dict():
    cfg = load(["detector=chi2", "attack=noise"])
    env = make_env(cfg, 3, detector={"threshold": 5.0, "sigma": 0.01})
    _rollout(env, 40)
    sd = _detector(env).state_dict()
    assert {"x_hat", "u_prev", "s_alarm", "s_calm", "s_buf", "s_pos"} <= set(sd)
    assert int(sd["s_pos"]) == 40 % cfg.detector.window and float(sd["s_buf"].abs().sum()) > 0


def test_extended_observation_carries_the_detector_statistic_and_alarm():
    from cps_bench.controllers.base import controller_of

    plain = make_env(load(["controller=pid", "controller.obs=extended"]), 2)
    cfg = load(["controller=pid", "controller.obs=extended", "detector=cusum", "attack=fdi"])
    env = make_env(cfg, 2, detector={"threshold": 5.0, "sigma": 0.01})
    ctrl = controller_of(env)
    assert ctrl.obs_dim == controller_of(plain).obs_dim + 2
    ctrl.freeze_norm(True)  # unnormalised rows: the statistic and the alarm as they are
    td = _rollout(env, 200)
    n = int(ctrl.norm.sum.numel())
    obs = td["next", "observation"]
    torch.testing.assert_close(obs[..., n - 2], td["next", "detector", "stat"])
    torch.testing.assert_close(obs[..., n - 1], td["next", "detector", "alarm"].float())
    assert bool(td["next", "detector", "alarm"].any())
    check_env_specs(env)
