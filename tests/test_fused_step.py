"""The fused-step benchmark (experiments/bench_fused_step.py) computes what make_env computes.

Its pure function of the RL-PID step, fed from the env's generator in the env's order, must
give the env's observations and rewards bit for bit over two episodes and the reset between
them; a task it does not cover is refused.
"""

from __future__ import annotations

import pytest
import torch

from cps_bench.assembly import make_env
from cps_bench.config import load
from experiments.bench_fused_step import (
    OVERRIDES,
    SECTIONS,
    FusedRunner,
    aot_fused_step,
    check_env_equal,
    check_equal,
    draw,
    make_fused_step,
)


def _cfg(*extra):
    return load([*OVERRIDES, "episode.steps=40", *extra])


def _actions(cfg, n):
    torch.manual_seed(3)
    env = make_env(cfg, n, attacks=cfg.train.attacks)
    return env, [env.action_spec.rand() for _ in range(8)]


@pytest.mark.parametrize("num_envs", [1, 16])
def test_the_fused_step_equals_the_env(num_envs):
    cfg = _cfg()
    env, actions = _actions(cfg, num_envs)
    assert check_equal(cfg, num_envs, make_fused_step(env), actions, 2 * 40 + 5)


def test_the_env_with_the_fused_step_equals_the_env():
    """install(): every entry of every step, the next roots, the final state dict."""
    cfg = _cfg()
    env, actions = _actions(cfg, 5)
    assert check_env_equal(cfg, 5, make_fused_step(env), actions, 2 * 40 + 5)


def test_a_changed_fused_step_is_caught():
    cfg = _cfg()
    env, actions = _actions(cfg, 8)
    step = make_fused_step(env)

    def off_by_a_little(fixed, state, *draws):
        fixed = dict(fixed, c_fdi=fixed["c_fdi"] * 1.001)  # a 0.1 % larger FDI offset
        return step(fixed, state, *draws)

    assert not check_equal(cfg, 8, off_by_a_little, actions, 2 * 40 + 5)
    assert not check_env_equal(cfg, 8, off_by_a_little, actions, 2 * 40 + 5)


def test_tasks_it_does_not_cover_are_refused():
    for extra in (["controller.obs=extended"], ["reward=exp"], ["attack.target=actuator"]):
        cfg = _cfg(*extra)
        env = make_env(cfg, 2, attacks=cfg.train.attacks)
        with pytest.raises(ValueError, match="covers"):
            FusedRunner(env, make_fused_step(env), [])


@pytest.mark.slow
def test_the_compiled_fused_step_equals_the_env():
    cfg = _cfg()
    env, actions = _actions(cfg, 16)
    compiled = torch.compile(make_fused_step(env), fullgraph=True, dynamic=False)
    assert check_equal(cfg, 16, compiled, actions, 2 * 40 + 5)
    assert check_env_equal(cfg, 16, compiled, actions, 2 * 40 + 5)


@pytest.mark.slow
def test_the_fused_step_compiled_ahead_of_time_equals_the_env(tmp_path):
    """torch.export + AOTInductor for the batch size, called through the package's loader."""
    cfg = _cfg()
    env, actions = _actions(cfg, 16)
    aot = aot_fused_step(env, tmp_path)
    assert (tmp_path / "fused_step_16.pt2").is_file()
    assert check_equal(cfg, 16, aot, actions, 2 * 40 + 5)
    assert check_env_equal(cfg, 16, aot, actions, 2 * 40 + 5)


@pytest.mark.slow
def test_the_sections_compile_to_one_kernel_each_and_the_same_arithmetic():
    """compile_probe.py's split: a graph break between the parts, each part one kernel."""
    import torch._inductor.config as inductor_config

    from experiments.compile_probe import kernel_us

    cfg = _cfg()
    env, actions = _actions(cfg, 8)
    assert check_equal(cfg, 8, make_fused_step(env, sections=True), actions, 2 * 40 + 5)
    with inductor_config.patch({"cpp.enable_kernel_profile": True}):
        fn = torch.compile(make_fused_step(env, sections=True))
        run = FusedRunner(env, fn, actions)
        run()
        args = (run.fixed, run.state, *draw(run.gen, run.B, run.S), actions[0])
        kernels = kernel_us(lambda: fn(*args), calls=3)
    assert len(kernels) == len(SECTIONS)
    assert all(us > 0 for _, us in kernels)
