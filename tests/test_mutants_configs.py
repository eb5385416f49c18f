"""Bad-input checks of the reward and baseline-controller schemas.

Each bad value must give one line ``<key>=<value> is not allowed: <what is allowed>``
naming the key exactly as the user writes it on the command line and showing the value
the user gave; each boundary value the message calls allowed must load.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cps_bench.config.schema import ConfigError, load
from cps_bench.controllers.assembly import open_loop_env
from cps_bench.controllers.koopman_wrapper import collect_id_data

# (overrides, key, the value as the user gave it, a phrase of what is allowed)
BAD = [
    (["reward=exp", "reward.alpha=nan"], "reward.alpha", math.nan, "finite"),
    (["reward=exp", "reward.alpha=inf"], "reward.alpha", math.inf, "finite"),
    (["reward=lin", "reward.alpha_err=nan"], "reward.alpha_err", math.nan, "finite"),
    (["reward=lin", "reward.alpha_err=-inf"], "reward.alpha_err", -math.inf, "finite"),
    (["reward=pro", "reward.kappa=nan"], "reward.kappa", math.nan, "finite"),
    (["reward=pro", "reward.kappa=inf"], "reward.kappa", math.inf, "finite"),
    (["controller=adaptive", "controller.forgetting=1.5"], "controller.forgetting", 1.5, "(0, 1]"),
    (["controller=adaptive", "controller.forgetting=0"], "controller.forgetting", 0.0, "(0, 1]"),
    (["controller=adaptive", "controller.theta0=[0.9]"], "controller.theta0", [0.9], "2 numbers"),
    (["controller=adaptive", "controller.cl_damping=0"], "controller.cl_damping", 0.0, "> 0"),
    (["controller=adaptive", "controller.cl_damping=-1"], "controller.cl_damping", -1.0, "> 0"),
    (["controller=adaptive", "controller.dead_zone=-0.01"], "controller.dead_zone", -0.01, ">= 0"),
    (["controller=koopman", "controller.id_episodes=0"], "controller.id_episodes", 0, ">= 1"),
    (["algo=ppo", "algo.entropy_coef=-0.01"], "algo.entropy_coef", -0.01, ">= 0"),
    (["controller.i_max=-2"], "controller.i_max", -2.0, "> 0"),
]


@pytest.mark.parametrize("overrides,key,value,allowed", BAD, ids=[o[-1] for o, *_ in BAD])
def test_bad_value_names_key_and_value(overrides, key, value, allowed):
    with pytest.raises(ConfigError) as exc:
        load(overrides)
    msg = str(exc.value)
    assert "\n" not in msg
    assert exc.value.key == key
    head, sep, why = msg.partition(" is not allowed: ")
    assert sep and head == f"{key}={value!r}", msg
    assert allowed in why, msg


def test_adaptive_rejects_an_action_and_says_why():
    """The adaptive baseline has nothing to learn: an action is refused with the reason."""
    with pytest.raises(ConfigError) as exc:
        load(["controller=adaptive", "controller.action_scale=[1.0]"])
    assert exc.value.key == "controller.action_scale"
    msg = str(exc.value)
    assert msg.startswith("controller.action_scale=[1.0] is not allowed: must be [] (")
    assert "adaptive" in msg and "learnable" in msg, msg


def test_adaptive_boundary_values_load():
    """The limits the messages state are inclusive where they say so."""
    c = load(
        ["controller=adaptive", "controller.forgetting=1", "controller.dead_zone=0"]
    ).controller
    assert (c.forgetting, c.dead_zone) == (1.0, 0.0)


def test_koopman_identifies_from_a_single_episode():
    """``controller.id_episodes=1`` ("must be >= 1") loads and identifies from one episode."""
    cfg = load(["controller=koopman", "controller.id_episodes=1", "controller.id_steps=120"])
    assert cfg.controller.id_episodes == 1
    Y, U, Y_next = collect_id_data(
        cfg,
        episodes=cfg.controller.id_episodes,
        steps=cfg.controller.id_steps,
        seed=cfg.seed,
        open_loop_env=open_loop_env(cfg),
    )
    assert Y.shape == U.shape == Y_next.shape == (120,)
    assert np.isfinite(Y).all() and np.isfinite(Y_next).all()
    # one episode is a single time series: each next measurement is the following sample
    np.testing.assert_array_equal(Y_next[:-1], Y[1:])


@pytest.mark.parametrize("key", ["controller.i_max", "controller.simc_tau_c"])
def test_pid_positive_limits_give_the_documented_line(key):
    """A PID limit at 0 gives exactly ``<key>=0.0 is not allowed: must be > 0``.

    The same wording as every other "> 0" check of the project (``schemas.positive``), so
    the one-line errors read alike whichever key is wrong.
    """
    with pytest.raises(ConfigError) as exc:
        load([f"{key}=0"])
    assert str(exc.value) == f"{key}=0.0 is not allowed: must be > 0"
