"""The oracle (``controller=mpc controller.oracle=true``): what it sees, and that it bounds the others."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cps_bench.config.schema import ConfigError, load
from cps_bench.controllers.mpc import OracleMPCWrapper
from cps_bench.evaluation.evaluate import evaluate, run_scenario

SMALL = ["eval.episodes=4", "eval.timing_steps=20", "seed=3"]


def _oracle(*extra):
    return load(["controller=mpc", "controller.oracle=true", *SMALL, *extra])


@pytest.mark.parametrize(
    "overrides, reason",
    [
        (["controller=pid"], "only controller=mpc has an oracle (got controller=pid)"),
        (["controller=adaptive"], "only controller=mpc has an oracle"),
        (["controller=mpc", "algo=ppo"], "needs algo=none (got algo=ppo)"),
        (["controller=mpc", "detector=cusum"], "needs detector=none (got detector=cusum)"),
    ],
)
def test_oracle_is_refused_outside_the_fixed_mpc(overrides, reason):
    with pytest.raises(ConfigError) as exc:
        load([*overrides, "controller.oracle=true"])
    msg = str(exc.value)
    assert msg.startswith("controller.oracle=True is not allowed: ")
    assert reason in msg
    assert "\n" not in msg


def test_run_name_marks_the_oracle():
    from cps_bench.run import run_name

    assert run_name(_oracle()) == "mpc-oracle__none__lya__s3"
    assert run_name(load(["controller=mpc", "seed=3"])) == "mpc__none__lya__s3"


def test_bad_oracle_weights_name_the_key():
    with pytest.raises(
        ConfigError, match=r"^controller.oracle_weights='best' is not allowed: one of bound, fixed"
    ):
        _oracle("controller.oracle_weights=best")


@pytest.mark.slow  # test_oracle_is_no_worse_than_its_closest_competitors: the bound on lpv
@pytest.mark.parametrize("plant", ["second_order", "tank"])
def test_the_oracle_runs_on_every_plant_and_bounds_the_mpc(plant):
    """The plant's true model (two states; the tank's linearisation) behind the oracle."""
    suite = ["eval.scenarios=[none,fdi]", "eval.heldout=[]", f"plant={plant}"]
    oracle = {r["scenario"]: r["mse"] for r in evaluate(_oracle(*suite)).rows}
    mpc = {r["scenario"]: r["mse"] for r in evaluate(load(["controller=mpc", *SMALL, *suite])).rows}
    for sc in oracle:
        assert oracle[sc] <= mpc[sc] * (1 + REL_TOL), (plant, sc, oracle[sc], mpc[sc])


def test_nothing_of_the_attack_reaches_the_oracle_but_its_window():
    """Sensor and actuator attacks leave its loop unchanged; windows and flags stay."""
    cfg = _oracle()
    ref = run_scenario(cfg, "none", policy=None, norm_state=None, seed=11)
    for sc in ("fdi", "noise", "drift_act", "fdi_act", "noise_act", "replay"):
        res = run_scenario(cfg, sc, policy=None, norm_state=None, seed=11)
        np.testing.assert_array_equal(res.arrays["y"], ref.arrays["y"])
        np.testing.assert_array_equal(res.arrays["u"], ref.arrays["u"])
        assert res.arrays["attack"].sum() > 0  # the ground truth still marks the window
    # the windows (and hence the KPI windows) are the fixed MPC's of the same seed
    mpc = run_scenario(load(["controller=mpc", *SMALL]), "fdi_act", policy=None, norm_state=None,
                       seed=11)  # fmt: skip
    att = run_scenario(cfg, "fdi_act", policy=None, norm_state=None, seed=11)
    np.testing.assert_array_equal(att.arrays["k_a"], mpc.arrays["k_a"])
    np.testing.assert_array_equal(att.arrays["tau"], mpc.arrays["tau"])
    assert not np.array_equal(att.arrays["y_meas"], att.arrays["y"])  # the others' sensor


def test_oracle_weights_bound_is_the_smallest_move_penalty():
    cfg = _oracle()
    from cps_bench.controllers.assembly import make_env
    from cps_bench.controllers.base import controller_of

    w = controller_of(make_env(cfg, 2))
    assert isinstance(w, OracleMPCWrapper)
    np.testing.assert_allclose(w.st.params.numpy(), [[100.0, 0.01]] * 2, rtol=1e-6)
    fixed = controller_of(make_env(_oracle("controller.oracle_weights=fixed"), 2))
    np.testing.assert_allclose(fixed.st.params.numpy(), [[1.0, 0.1]] * 2, rtol=1e-6)


# The tolerance of the bound. The oracle's QP minimises its own horizon cost (a move penalty
# rho = 1e-4 > 0, a horizon of 20 steps, a constant reference), not the episode's MSE, so it
# is not exactly the minimum-MSE controller: a controller with a slightly different model or
# gain may land a hair below it. Measured on this suite the closest competitor (the nominal
# MPC at the oracle's weights on an ideal channel) stays 0.15 % above it in `none`; 0.5 % is
# allowed.
REL_TOL = 5e-3
SUITE = ["eval.scenarios=[none,drift,noise,dos,fdi]", "eval.heldout=[fdi_act,noise_act,replay]"]
CLOSEST = [
    ["controller=mpc"],
    ["controller=mpc", "controller.w_init=[100.0,0.01]", "channel=ideal"],  # its cost, no noise
]
OTHERS = [
    ["controller=pid"],
    ["controller=pid", "controller.tuning=simc"],
    ["controller=mpc", "controller.w_init=[100.0,0.01]"],  # the oracle's cost, nominal model
    ["controller=mpc", "channel=ideal"],
    ["controller=adaptive"],
    ["controller=koopman"],
]


def _mse(ev) -> dict[str, float]:
    return {r["scenario"]: r["mse"] for r in ev.rows}


@pytest.fixture(scope="module")
def oracle_mse() -> dict[str, float]:
    out = _mse(evaluate(_oracle(*SUITE)))
    assert len(out) == 10  # 8 scenarios, all, all_heldout
    return out


def _check_bound(oracle: dict[str, float], others: list[list[str]]) -> list[float]:
    margins = []
    for extra in others:
        other = _mse(evaluate(load([*extra, *SMALL, *SUITE])))
        assert other.keys() == oracle.keys()
        for sc, v in other.items():
            assert oracle[sc] <= v * (1 + REL_TOL), (extra, sc, oracle[sc], v)
            margins.append(v / oracle[sc])
    return margins


@pytest.mark.slow  # a small study: the oracle and its competitors on every scenario
def test_oracle_is_no_worse_than_its_closest_competitors(oracle_mse):
    margins = _check_bound(oracle_mse, CLOSEST)
    assert min(margins) < 1.01  # the suite holds a close competitor: the bound is tight


@pytest.mark.slow
def test_oracle_is_no_worse_than_any_other_controller_in_any_scenario(oracle_mse):
    _check_bound(oracle_mse, OTHERS)


@pytest.mark.slow
def test_rl_mpc_at_its_most_aggressive_is_bounded_too(oracle_mse):
    """An RL-MPC policy that holds w_du at its lowest reachable value (action -1)."""
    cfg = load(["controller=mpc", *SMALL, *SUITE])

    def policy(td):
        td.set("action", -torch.ones(td.batch_size[0], 1))
        return td

    other = _mse(evaluate(cfg, policy=policy))
    for sc, v in other.items():
        assert oracle_mse[sc] <= v * (1 + REL_TOL), (sc, oracle_mse[sc], v)
