"""Behaviour of the environment's attacks, plant and reference that the other env tests leave open.

Each test states a property a user of the environment relies on: an attack's magnitude is
exact in a float64 environment, an environment loaded from a state dict keeps each
episode's attack type, stepping on after the last step without a reset keeps working,
the done flags have the shape of their spec, the reference table has the dtype asked for,
and a bad attack or reward value names its key.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import torch

from cps_bench.config.registry import ATTACKS
from cps_bench.config.schema import ConfigError, load
from cps_bench.controllers.assembly import make_env
from cps_bench.envs.draws import Draws
from cps_bench.envs.reference import reference_table
from cps_bench.envs.timing import AttackTiming

N = 40  # episode steps; attack.timing=fixed puts the window at [20, 28)


def _cfg(*over):
    return load(["channel=ideal", "attack.timing=fixed", f"episode.steps={N}", *over])


def _step(env, td, u: float):
    td.set("action", torch.full((env.num_envs, 1), u, dtype=td.get("y_meas").dtype))
    return env.step(td)["next"]


def test_drift_bias_is_exact_in_a_float64_environment():
    """``y_meas - y = ρ (k - k_a) Ts`` to float64 precision (ρ = 0.1 is no float32 number)."""
    cfg = _cfg("attack=drift")
    env = make_env(cfg, 2, controller=False, reward=False, dtype=torch.float64)
    td = env.reset()
    rate, Ts, k_a, k_b = cfg.attack.rate, cfg.plant.Ts, 20, 28
    seen = 0
    for _ in range(N):
        td = _step(env, td, 1.0)
        k = int(td.get(("plant", "k"))[0])
        bias = td.get("y_meas") - td.get(("plant", "y"))
        want = rate * (k - k_a) * Ts if k_a <= k < k_b else 0.0
        assert bias.dtype == torch.float64
        torch.testing.assert_close(bias, torch.full_like(bias, want), rtol=0.0, atol=1e-14)
        seen += k_a < k < k_b
    assert seen == k_b - k_a - 1  # the window was crossed with a non-zero bias


def test_env_loaded_from_a_state_dict_keeps_each_episodes_attack_type():
    """Mixed dos/fdi episodes mid-attack: a new env loaded with the state continues identically.

    The new env was never reset, so every episode of it starts as the first type (dos);
    only the loaded state can tell it which episodes carry fdi.
    """
    cfg = _cfg()
    types = ["dos", "fdi"]
    env = make_env(cfg, 8, attacks=types, seed=5, controller=False, reward=False)
    td = env.reset()
    ids = td.get(("attack", "id"))
    assert len(set(ids.tolist())) == 2  # both types in the batch
    for i in range(23):  # into the window [20, 28): DoS holds y(k_a), FDI adds b
        td = _step(env, td, 1.0 + 0.1 * i)
    other = make_env(cfg, 8, attacks=types, seed=99, controller=False, reward=False)
    other.load_state_dict(env.state_dict())
    td_a, td_b = td.clone(), td.clone()
    y = []
    for i in range(4):
        td_a, td_b = _step(env, td_a, 3.0 - i), _step(other, td_b, 3.0 - i)
        assert torch.equal(td_a.get("y_meas"), td_b.get("y_meas")), i
        assert torch.equal(td_a.get(("attack", "id")), ids)
        y.append(td_a.get("y_meas"))
    fdi = ids == ATTACKS.index("fdi")
    # not vacuous: the FDI episodes move with the plant, the DoS episodes hold one value
    assert (y[-1][fdi] - y[0][fdi]).abs().min() > 1e-3
    assert torch.equal(y[-1][~fdi], y[0][~fdi])


def test_replay_env_steps_on_after_the_last_step_without_a_reset():
    """Past ``k = N`` the episode keeps stepping (reference held at its last value)."""
    cfg = _cfg("attack=replay", "attack.start=0.5", "attack.end=0.525")  # window [20, 21)
    env = make_env(cfg, 2, controller=False, reward=False)
    td = env.reset()
    r_end = None
    for _ in range(N + 5):
        td = _step(env, td, 0.5)
        if int(td.get(("plant", "k"))[0]) == N:
            r_end = td.get(("ref", "r")).clone()
    assert td.get(("plant", "k")).tolist() == [N + 5, N + 5]
    assert torch.equal(td.get("y_meas"), td.get(("plant", "y")))  # outside the window
    assert torch.equal(td.get(("ref", "r")), r_end)


def test_done_flags_have_the_spec_shape_and_end_every_episode_at_step_n():
    B = 3
    env = make_env(_cfg(), B, controller=False, reward=False)
    td = env.reset()
    for k in range(1, N + 1):
        td = _step(env, td, 0.0)
        for key in ("done", "truncated", "terminated"):
            assert td.get(key).shape == env.full_done_spec[key].shape == (B, 1), key
        assert td.get("truncated").squeeze(-1).tolist() == [k == N] * B, k
        assert torch.equal(td.get("done"), td.get("truncated"))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_reference_table_has_the_dtype_asked_for(dtype):
    r = reference_table(4, 1.0, [0.0, 2.0], [0.1, 0.3], dtype=dtype)
    assert r.dtype == dtype
    assert r.tolist() == [torch.tensor(v, dtype=dtype).item() for v in (0.1, 0.1, 0.3, 0.3, 0.3)]


# (overrides, key, the value as the user gave it, a phrase of what is allowed)
BAD = [
    (["attack=noise", "attack.gain=-1"], "attack.gain", -1.0, ">= 0"),
    (["reward=lya", "reward.kappa=nan"], "reward.kappa", math.nan, "finite"),
    (["reward=lya", "reward.kappa=-inf"], "reward.kappa", -math.inf, "finite"),
]


@pytest.mark.parametrize("overrides,key,value,allowed", BAD, ids=[o[-1] for o, *_ in BAD])
def test_bad_attack_or_reward_value_names_key_and_value(overrides, key, value, allowed):
    with pytest.raises(ConfigError) as exc:
        load(overrides)
    msg = str(exc.value)
    assert "\n" not in msg and exc.value.key == key
    head, sep, why = msg.partition(" is not allowed: ")
    assert sep and head == f"{key}={value!r}", msg
    assert allowed in why, msg


def test_attack_timing_built_directly_lists_the_allowed_timings():
    """The window's own check (for a config built without ``load``) names what is allowed."""
    cfg = SimpleNamespace(timing="sometimes")
    with pytest.raises(ValueError) as exc:
        AttackTiming(cfg, n_steps=10, num_envs=2, draws=Draws(0))
    assert str(exc.value) == "attack.timing='sometimes': one of random, fixed"
