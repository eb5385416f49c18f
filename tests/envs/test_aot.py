"""The env's step compiled ahead of time (cps_bench.envs.aot) is the eager step, bit for bit.

Every output of a rollout with partial resets and the final state dict hash the same
(``experiments/rollout_digest.py``'s digest); a configuration that cannot be compiled is
refused in one line and the env steps eagerly on, from where it was.
"""

from __future__ import annotations

import warnings

import pytest
import torch

from cps_bench.config.schema import load
from cps_bench.controllers.assembly import make_env
from cps_bench.envs.aot import Refused, compile_ahead, uncompile
from experiments.rollout_digest import digest


def _env(*overrides, n=6):
    cfg = load(["episode.steps=30", "channel=lossy", *overrides])
    return make_env(cfg, n, attacks=list(cfg.train.attacks))


def _compiled(env):
    return env.__dict__.get("_compiled_core")


@pytest.mark.slow  # compiling takes ~30 s; the backend is off by default
def test_the_compiled_step_is_the_eager_one(tmp_path):
    """Training mix, lossy channel, default reward and observation; 75 steps with partial
    resets: one compile, the same digest."""
    env = compile_ahead(_env(), tmp_path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        got = digest(env)  # its first step traces and compiles
    assert got == digest(_env())
    assert _compiled(env).compiles == 1
    assert not [w for w in caught if "LeafSpec" in str(w.message)]  # torch's, filtered
    assert list(tmp_path.glob("*.pt2"))


@pytest.mark.slow
@pytest.mark.parametrize(
    "overrides",
    [
        ["plant=tank"],
        ["controller=adaptive"],
        ["attack.target=actuator"],
        ["controller.action_mode=log_increment", "reward=lin", "reward.du_penalty=square"],
    ],
)
def test_other_plants_controllers_and_attacks_compile_to_the_eager_step(tmp_path, overrides):
    assert digest(compile_ahead(_env(*overrides), tmp_path)) == digest(_env(*overrides))


@pytest.mark.slow
def test_a_seed_set_compiles_to_its_eager_step(tmp_path):
    cfg = load(["episode.steps=30", "channel=lossy"])

    def make():
        return make_env(cfg, 3, seeds=[0, 1], attacks=list(cfg.train.attacks))

    assert digest(compile_ahead(make(), tmp_path)) == digest(make())


@pytest.mark.slow
def test_freezing_the_normaliser_compiles_a_second_variant(tmp_path):
    """What the trace bakes in from python (the normaliser updating) is a key: frozen mid-run,
    the env compiles again and stays the eager one."""
    env, ref = compile_ahead(_env(), tmp_path), _env()
    torch.manual_seed(0)
    actions = [env.action_spec.rand() for _ in range(40)]
    ta, tb = env.reset(), ref.reset()
    for i, a in enumerate(actions):
        if i == 20:
            env.transform[2].norm.frozen = ref.transform[2].norm.frozen = True
        ta.set("action", a)
        tb.set("action", a)
        (oa, ta), (ob, tb) = env.step_and_maybe_reset(ta), ref.step_and_maybe_reset(tb)
        assert torch.equal(oa["next", "observation"], ob["next", "observation"]), i
        assert torch.equal(oa["next", "reward"], ob["next", "reward"]), i
    assert _compiled(env).compiles == 2


def test_an_env_without_the_fast_step_is_refused_at_once():
    cfg = load(["episode.steps=30", "detector=cusum"])
    env = make_env(cfg, 2, detector={"threshold": 1.0, "sigma": 1.0})
    with pytest.raises(Refused, match=r"^compile_ahead: this env takes TorchRL's transform step"):
        compile_ahead(env)


def _first_steps_equal(env, ref, steps=5):
    torch.manual_seed(1)
    ta, tb = env.reset(), ref.reset()
    for _ in range(steps):
        a = env.action_spec.rand()
        ta.set("action", a)
        tb.set("action", a)
        (oa, ta), (ob, tb) = env.step_and_maybe_reset(ta), ref.step_and_maybe_reset(tb)
        if not torch.equal(oa["next", "observation"], ob["next", "observation"]):
            return False
    return True


def test_a_step_that_cannot_be_traced_is_refused_and_the_env_steps_eagerly():
    """The MPC's solve branches on data: refused at the first step, in one line; the env is
    uncompiled and continues as the eager env does (nothing of it moved)."""
    env, ref = _env("controller=mpc", n=2), _env("controller=mpc", n=2)
    compile_ahead(env)
    td, _ = env.reset(), ref.reset()  # both envs reset as often
    td.set("action", env.action_spec.rand())
    with pytest.raises(Refused, match=r"^compile_ahead: this configuration's step cannot be"):
        env.step(td)
    assert _compiled(env) is None
    assert _first_steps_equal(env, ref)


def test_a_step_that_changes_python_state_is_refused(monkeypatch):
    env = _env(n=2)
    channel = env.transform[0]
    measure = type(channel).measure

    def counting(self, *args):
        self.calls = getattr(self, "calls", 0) + 1  # python state a kernel cannot keep
        return measure(self, *args)

    monkeypatch.setattr(type(channel), "measure", counting)
    compile_ahead(env)
    td = env.reset()
    td.set("action", env.action_spec.rand())
    with pytest.raises(Refused, match=r"python state .*transforms\.0\.calls; step"):
        env.step(td)


def test_a_draw_outside_the_envs_draws_is_refused(monkeypatch):
    env = _env(n=2)
    channel = env.transform[0]
    measure = type(channel).measure

    def noisy(self, *args):
        y = measure(self, *args)
        return y + 0.0 * torch.rand(y.shape)  # not from env.draws

    monkeypatch.setattr(type(channel), "measure", noisy)
    compile_ahead(env)
    td = env.reset()
    td.set("action", env.action_spec.rand())
    with pytest.raises(Refused, match=r"draws outside the env's Draws"):
        env.step(td)


def test_uncompile_gives_the_eager_step_back():
    env = compile_ahead(_env(n=2))
    assert _compiled(env) is not None
    uncompile(env)
    assert _compiled(env) is None
    assert _first_steps_equal(env, _env(n=2))
