"""controller.action_mode: residual (zero action = the fixed controller), increment, log_increment."""

from __future__ import annotations

import math

import pytest
import torch

from cps_bench.config.schema import ConfigError, load
from cps_bench.controllers.action_modes import ActionMap
from cps_bench.controllers.assembly import make_env
from cps_bench.controllers.base import controller_of
from cps_bench.evaluation.evaluate import run_scenario

PAPER = ["controller.action_mode=increment", "controller.obs=paper"]


def _rollout(overrides, actions, B=3, attacks=("noise",)):
    env = make_env(load(overrides), B, attacks=list(attacks), seed=11)
    td = env.reset()
    ys, params = [], []
    for a in actions:
        td.set("action", a.expand(B, -1))
        td = env.step(td)["next"]
        ys.append(td["plant", "y"].clone())
        params.append(td["controller", "params"].clone())
    return torch.stack(ys), torch.stack(params), env


@pytest.mark.parametrize("controller", ["pid", "mpc"])
def test_residual_zero_action_reproduces_fixed_controller_exactly(controller):
    n = 80
    fixed = [f"controller={controller}", *PAPER]
    y_fixed, p_fixed, _ = _rollout(fixed, [torch.zeros(1, 3 if controller == "pid" else 2)] * n)
    res = [f"controller={controller}", "controller.action_mode=residual"]
    y_res, p_res, env = _rollout(res, [torch.zeros(1, 3 if controller == "pid" else 1)] * n)
    assert torch.equal(y_res, y_fixed)
    assert torch.equal(p_res, p_fixed)
    assert controller_of(env).action_dim == (3 if controller == "pid" else 1)


def test_residual_zero_action_is_the_baseline_in_the_evaluation_suite():
    cfg = load(["controller=mpc", "controller.action_mode=residual", "eval.episodes=2"])
    base = run_scenario(cfg, "dos", policy=None, norm_state=None, seed=5)

    def zero(td):
        td.set("action", torch.zeros(td.batch_size[0], 1))
        return td

    pol = run_scenario(cfg, "dos", policy=zero, norm_state=None, seed=5)
    assert base.arrays["y"].tobytes() == pol.arrays["y"].tobytes()


def test_residual_log_mapping_and_bounds_by_hand():
    env = make_env(load(["controller=mpc", "controller.residual_scale=[2.0]"]), 3)
    ctrl = controller_of(env)
    spec = env.action_spec
    assert spec.space.low.tolist() == [[-1.0]] * 3 and spec.space.high.tolist() == [[1.0]] * 3
    td = env.reset()
    td.set("action", torch.tensor([[0.5], [-1.0], [1.0]]))
    td = env.step(td)["next"]
    w = td["controller", "params"]
    # w_du = 0.1 exp(2 a), w_y stays at 1; every value within [0.01, 10]
    want = torch.tensor([0.1 * math.exp(1.0), 0.1 * math.exp(-2.0), 0.1 * math.exp(2.0)])
    torch.testing.assert_close(w[:, 1], want)
    assert torch.equal(w[:, 0], torch.ones(3))
    # no integration: the same action twice gives the same weights
    td.set("action", torch.tensor([[0.5], [-1.0], [1.0]]))
    torch.testing.assert_close(env.step(td)["next", "controller", "params"], w)
    assert ctrl.action_map.mode == "residual"


def test_residual_clips_to_the_bounds():
    m = ActionMap(
        "residual",
        torch.tensor([1.0, 0.5, 0.05]),
        torch.zeros(3),
        torch.tensor([10.0, 10.0, 2.0]),
        action_scale=[0.1, 0.1, 0.02],
        driven=[0, 1, 2],
        residual_scale=[5.0, 5.0, 5.0],
        num_envs=1,
    )
    out = m.apply(m.init.expand(1, 3), torch.tensor([[1.0, 1.0, -1.0]]))
    want = torch.tensor([[10.0, min(10.0, 0.5 * math.exp(5.0)), 0.05 * math.exp(-5.0)]])
    torch.testing.assert_close(out, want)


def test_increment_unchanged():
    env = make_env(load(["controller=pid", *PAPER, "channel=ideal"]), 2)
    td = env.reset()
    for _ in range(3):
        td.set("action", torch.tensor([[0.1, -0.1, 0.02], [-0.1, 0.1, -0.02]]))
        td = env.step(td)["next"]
    want = torch.tensor([[1.3, 0.2, 0.11], [0.7, 0.8, 0.0]])  # clip(K + 3 a), Kd >= 0
    torch.testing.assert_close(td["controller", "params"], want)
    assert env.action_spec.space.high[0].tolist() == pytest.approx([0.1, 0.1, 0.02])


def test_log_increment_is_mean_reverting_and_bounded():
    m = ActionMap(
        "log_increment",
        torch.tensor([1.0, 0.1]),
        torch.tensor([0.1, 0.01]),
        torch.tensor([100.0, 10.0]),
        action_scale=[1.0, 0.1],
        driven=[1],
        residual_scale=[0.2],
        revert=0.1,
        num_envs=1,
    )
    p = m.init.expand(1, 2)
    f = 0.0
    for _ in range(200):
        p = m.apply(p, torch.ones(1, 1))
        f = 0.9 * f + 0.2
    # f_k = 0.9 f_{k-1} + 0.2 -> the bound c / eta = 2
    assert f == pytest.approx(2.0, abs=1e-6)
    torch.testing.assert_close(p[0, 1], torch.tensor(0.1 * math.exp(f)))
    m.reset(torch.tensor([True]))
    torch.testing.assert_close(m.apply(p, torch.zeros(1, 1)), m.init.expand(1, 2))


@pytest.mark.parametrize(
    ("overrides", "key"),
    [
        (["controller.action_mode=sideways"], "controller.action_mode"),
        (["controller=mpc", "controller.residual_scale=[1.0,1.0]"], "controller.residual_scale"),
        (["controller.residual_scale=[1.0,0.0,1.0]"], "controller.residual_scale"),
        (["controller.revert=1.0"], "controller.revert"),
        (["controller.obs=everything"], "controller.obs"),
    ],
)
def test_bad_values_name_the_key(overrides, key):
    with pytest.raises(ConfigError) as err:
        load(overrides)
    assert err.value.key == key
