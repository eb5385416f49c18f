"""Env behaviour that surviving mutants showed untested: the detector's delay-widened
residual scale, the reward's error on an unknown shape, a non-strict partial state load."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from tensordict import TensorDict

from cps_bench.config.base import ConfigError
from cps_bench.config.registry import REWARDS
from cps_bench.config.schema import load
from cps_bench.controllers.assembly import make_env
from cps_bench.envs.detector import make_detector
from cps_bench.envs.rewards import Reward

SIGMA = 0.01


def _z_after_one_step(overrides: list[str]) -> float:
    """``z_1`` of the detector ``make_detector`` builds, from ``x̂ = 0`` with ``u_0 = 1``, ``y_1 = 0.5``."""
    cfg = load(["detector=cusum", *overrides])
    det = make_detector(cfg, num_envs=1, dtype=torch.float64, threshold=1e9, sigma=SIGMA)
    det._inv_call(TensorDict({"action": torch.ones(1, 1, dtype=torch.float64)}, [1]))
    out = det._call(TensorDict({"y_meas": torch.tensor([0.5], dtype=torch.float64)}, [1]))
    return float(out["detector", "z"][0])


@pytest.mark.parametrize("delay", [1, 3])
def test_detector_scale_widens_with_the_lossy_channels_delay(delay):
    # plant defaults: Ts 0.1, K 1.5, tau 2 +- 0.5; nominal model a = 0.95, b = 0.075
    Ts, K, tm, ts = 0.1, 1.5, 2.0, 0.5
    res = 0.5 - (Ts * K / tm) * 1.0  # y_1 - (a * 0 + b * u_0)
    mismatch = Ts / (tm - ts) - Ts / tm

    def z_by_hand(d: int) -> float:
        delta = mismatch + d * Ts / (tm - ts)
        return res / math.sqrt(SIGMA**2 + (delta * K * 1.0) ** 2)  # m = K u - x̂ = K

    lossy = _z_after_one_step(["channel=lossy", f"channel.max_delay={delay}"])
    assert lossy == pytest.approx(z_by_hand(delay), rel=1e-12)
    # on the ideal channel the packet delay does not count, whatever max_delay says
    ideal = _z_after_one_step(["channel=ideal", f"channel.max_delay={delay}"])
    assert ideal == pytest.approx(z_by_hand(0), rel=1e-12)
    assert abs(lossy) < abs(ideal)  # the wider scale makes the same residual less alarming


def test_an_unknown_reward_shape_names_the_key():
    cfg = dataclasses.replace(load([]).reward, name="nope")
    with pytest.raises(ConfigError) as exc:
        Reward(cfg, Ts=0.1, num_envs=2)
    msg = str(exc.value)
    assert "\n" not in msg
    assert msg.startswith("reward.name='nope' is not allowed: one of ")
    for name in REWARDS.names():
        assert name in msg


def test_env_load_state_dict_non_strict_loads_a_partial_state():
    cfg = load(["controller=pid"])
    src = make_env(cfg, 2, attacks=["fdi"], seed=0)
    dst = make_env(cfg, 2, attacks=["fdi"], seed=1)
    zeros = torch.zeros(src.action_spec.shape, dtype=src.action_spec.dtype)
    for env in (src, dst):
        td = env.reset()
        for _ in range(3):
            td = env.step(td.set("action", zeros))["next"]
    sd = src.state_dict()
    tau_before = dst.base_env.tau_ep.clone()
    assert not torch.equal(sd["base_env.tau_ep"], tau_before)  # the seeds drew other plants
    del sd["base_env.tau_ep"], sd["transforms.3.integ"]  # a partial state of plant and reward
    assert not torch.equal(dst.base_env.x, src.base_env.x)
    dst.load_state_dict(sd, strict=False)
    assert torch.equal(dst.base_env.x, src.base_env.x)  # the keys given are loaded
    assert torch.equal(dst.base_env.tau_ep, tau_before)  # the missing one is kept
    with pytest.raises(RuntimeError, match="tau_ep"):  # strict (the default) refuses it
        dst.load_state_dict(sd)
