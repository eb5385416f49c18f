"""The environment's step (one driver over the components) gives what TorchRL's step gives.

For every configuration, two environments of the same seed are stepped with the same
actions over episodes with partial resets: one with the env's own step (the driver over
the components' ``_inv_call`` / ``_step`` on light containers, and ``FastStepMDP``), one
with ``TransformedEnv``'s step and TorchRL's ``_StepMDP`` over the same transforms
(``experiments.rollout_digest.torchrl_step``). Every entry of every step's output, the keys
and their order, the state dict after the run and the controller's compute counters must
be the same: with a detector, the oracle, no controller wrapper, a seed set, scenario
groups, the training env's appended transforms, a transform that is not a component
anywhere in the chain, and a component whose methods a subclass overrides.
"""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import Transform

from cps_bench.config.schema import load
from cps_bench.controllers.assembly import make_env
from cps_bench.controllers.base import ControllerWrapper, controller_of
from experiments.rollout_digest import torchrl_step
from tests.trees import tree_diff

B = 6

CASES = {
    "pid, lossy, training mix, lya": ["channel=lossy", "reward=lya"],
    "pid paper task, exp": [
        "channel=lossy",
        "reward=exp",
        "controller.obs=paper",
        "controller.action_mode=increment",
    ],
    "pid residual, random magnitudes and timing, pro": [
        "reward=pro",
        "controller.action_mode=residual",
        "train.magnitudes=random",
        "attack.timing=random",
    ],
    "pid log increments, ideal channel, lin, square effort": [
        "channel=ideal",
        "reward=lin",
        "controller.action_mode=log_increment",
        "reward.du_penalty=square",
        "reward.cost=0.5",
    ],
    "actuator attacks": ["attack.target=actuator", "channel=lossy"],
    "mpc": ["controller=mpc", "channel=lossy"],
    "adaptive": ["controller=adaptive"],
    "tank plant": ["plant=tank", "channel=lossy"],
    "second-order plant": ["plant=second_order"],
    "lpv sinusoid": ["plant.tau_schedule=sinusoid", "channel=lossy"],
    "raw observations (DDPG sample norm)": ["algo=ddpg", "algo.obs_norm=sample"],
    "koopman": ["controller=koopman", "controller.id_steps=200"],
    "detector cusum, model response": ["detector=cusum", "channel=lossy"],
    "detector chi2, isolate response": ["detector=chi2", "detector.response=isolate"],
    "mpc oracle": ["controller=mpc", "controller.oracle=true"],
}
DETECTOR = {"detector": {"threshold": 1.0, "sigma": 1.0}}


def _pair(overrides, **kwargs):
    cfg = load(["episode.steps=30", *overrides])
    attacks = kwargs.pop("attacks", list(cfg.train.attacks))
    if any(o.startswith("detector=") for o in overrides):
        kwargs = {**DETECTOR, **kwargs}
    fast = make_env(cfg, B, attacks=attacks, **kwargs)
    slow = torchrl_step(make_env(cfg, B, attacks=attacks, **kwargs))
    return cfg, fast, slow


def _same(a, b, what: str) -> None:
    keys_a, keys_b = list(a.keys(True, True)), list(b.keys(True, True))
    assert keys_a == keys_b, f"{what}: keys {keys_a} != {keys_b}"
    for key in keys_a:
        x, y = a.get(key), b.get(key)
        assert x.dtype == y.dtype and x.shape == y.shape, f"{what}: {key}"
        assert torch.equal(x, y) or (
            x.is_floating_point()
            and torch.equal(x.isnan(), y.isnan())
            and torch.equal(x.nan_to_num(), y.nan_to_num())
        ), f"{what}: {key} differs"


def _run(cfg, fast, slow, steps: int) -> None:
    gen = torch.Generator().manual_seed(7)
    ta, tb = fast.reset(), slow.reset()
    for i in range(steps):
        a = fast.action_spec.rand()  # from the global generator: draw once, give both
        ta.set("action", a)
        tb.set("action", a.clone())
        if i % 11 == 5:  # a partial reset of some episodes
            mask = torch.rand(B, 1, generator=gen) < 0.5
            oa, ta = fast.step(ta), None
            ob, tb = slow.step(tb), None
            _same(oa, ob, f"step {i}")
            ta = oa["next"].clone().set("_reset", mask)
            tb = ob["next"].clone().set("_reset", mask.clone())
            ta, tb = fast.reset(ta), slow.reset(tb)
            _same(ta, tb, f"reset {i}")
            continue
        oa, ta = fast.step_and_maybe_reset(ta)
        ob, tb = slow.step_and_maybe_reset(tb)
        _same(oa, ob, f"step {i}")
        _same(ta, tb, f"step_mdp {i}")
    sa, sb = fast.state_dict(), slow.state_dict()
    assert list(sa) == list(sb)
    diff = tree_diff(sa, sb, ordered=True)
    assert not diff, diff
    wrappers = [t for t in fast.transform if isinstance(t, ControllerWrapper)]
    if wrappers:
        ca, cb = wrappers[0], controller_of(slow)
        assert (ca.fallbacks, ca.group_fallbacks) == (cb.fallbacks, cb.group_fallbacks)
        assert ca.last_compute_ns > 0 and cb.last_compute_ns > 0


@pytest.mark.parametrize("name", list(CASES))
def test_the_step_equals_torchrls_step(name):
    cfg, fast, slow = _pair(CASES[name])
    _run(cfg, fast, slow, 75)


def test_the_step_without_a_controller_wrapper():
    cfg, fast, slow = _pair(["channel=lossy"], controller=False)
    _run(cfg, fast, slow, 40)


def _seed_set_run(cfg, fast, slow, steps):
    global B
    B, old = 6, B
    try:
        _run(cfg, fast, slow, steps)
    finally:
        B = old


def test_the_step_with_a_seed_set():
    cfg = load(["episode.steps=30", "channel=lossy"])
    kw = dict(seeds=[0, 1], attacks=list(cfg.train.attacks))
    _seed_set_run(cfg, make_env(cfg, 3, **kw), torchrl_step(make_env(cfg, 3, **kw)), 70)


def test_the_step_with_scenario_groups():
    cfg = load(["episode.steps=30", "channel=lossy"])
    groups = [load([f"attack={a}"]).attack for a in ("noise", "dos")]
    kw = dict(seeds=[3, 4], attacks=None, attack_groups=groups)
    _seed_set_run(cfg, make_env(cfg, 3, **kw), torchrl_step(make_env(cfg, 3, **kw)), 70)


@pytest.mark.parametrize("critic", ["actor_obs", "privileged"])
def test_the_step_of_the_training_env(critic):
    """``make_train_env`` appends ``RewardSum`` (and ``PrivilegedInfo``): not components,
    they run on TensorDicts after the components."""
    from cps_bench.agents.training import make_train_env
    from cps_bench.envs.step import Component

    cfg = load(
        [
            "algo=ppo",
            "episode.steps=30",
            "channel=lossy",
            "train.num_envs=6",
            f"algo.critic={critic}",
        ]
    )
    fast, slow = make_train_env(cfg), torchrl_step(make_train_env(cfg))
    others = [t for t in fast.transform if not isinstance(t, Component)]
    assert len(others) == 1 + (critic != "actor_obs")
    _run(cfg, fast, slow, 70)


class Inverse(Transform):
    """Not a component, with an inverse path: it halves the action on its way to the plant."""

    def _inv_apply_transform(self, action):
        return action * 0.5


class Watch(Transform):
    """Not a component, on the measurement path: writes ``y + 1`` (the true output) under
    ``"seen"``."""

    def _call(self, next_tensordict):
        return next_tensordict.set("seen", next_tensordict.get(("plant", "y")) + 1.0)

    def transform_observation_spec(self, observation_spec):
        from torchrl.data import Unbounded

        observation_spec["seen"] = Unbounded(observation_spec.shape)
        return observation_spec


@pytest.mark.parametrize("where", ["appended", "after the attack", "first"])
def test_transforms_that_are_not_components_anywhere_in_the_chain(where):
    cfg = load(["episode.steps=30", "channel=lossy"])
    envs = []
    for wrap in (lambda e: e, torchrl_step):
        env = make_env(cfg, B, attacks=list(cfg.train.attacks))
        at = {"appended": len(env.transform), "after the attack": 2, "first": 0}[where]
        env.insert_transform(at, Inverse(in_keys_inv=["action"], out_keys_inv=["action"]))
        env.insert_transform(at + 1, Watch())
        envs.append(wrap(env))
    fast, slow = envs
    _run(cfg, fast, slow, 40)
    td = fast.reset()
    out = fast.step(td.set("action", torch.full((B, 1), 0.2)))["next"]
    assert torch.equal(out["seen"], out["plant", "y"] + 1.0)  # Watch ran on the step


def test_a_subclass_that_overrides_a_components_method_is_what_the_step_runs():
    """No override check: the step calls the transforms' own methods, so a component's
    subclass changes the env's step exactly as it changes TorchRL's."""
    cfg = load(["episode.steps=30", "channel=lossy"])

    def doubled(env):
        wrapper = controller_of(env)

        class Doubled(type(wrapper)):
            def _inv_call(self, tensordict):
                super()._inv_call(tensordict)
                return tensordict.set("action", tensordict.get("action") * 2.0)

        wrapper.__class__ = Doubled
        return env

    def build():
        return make_env(cfg, B, attacks=list(cfg.train.attacks))

    probe, plain = doubled(build()), build()
    td_a, td_p = probe.reset(), plain.reset()
    a = probe.action_spec.rand()
    u_a = probe.step(td_a.set("action", a))["next", "plant", "u"]
    u_p = plain.step(td_p.set("action", a.clone()))["next", "plant", "u"]
    assert not torch.equal(u_a, u_p)  # the override acts
    _run(cfg, doubled(build()), torchrl_step(doubled(build())), 40)


def test_an_input_with_next_takes_the_transform_step():
    cfg, fast, slow = _pair(["channel=lossy"])
    ta, tb = fast.reset(), slow.reset()
    a = fast.action_spec.rand()
    ta.set("action", a)
    tb.set("action", a.clone())
    oa, ob = fast.step(ta), slow.step(tb)
    oa.set("action", a)  # the root now carries "next": the preset merge of TransformedEnv
    ob.set("action", a.clone())
    _same(fast.step(oa), slow.step(ob), "with next")


def test_fast_step_mdp_on_crafted_roots():
    """Extra entries at the root and inside nested ones, a foreign nested TensorDict:
    FastStepMDP gives ``_StepMDP``'s root, and no nested TensorDict of the new root is one
    of the old root's."""
    from tensordict import TensorDict

    from cps_bench.envs.step import FastStepMDP

    env = make_env(load(["episode.steps=30"]), 3)
    td = env.reset()
    td.set("action", env.action_spec.rand())
    out = env.step(td)
    generic = _torchrl_step_mdp(env)
    fast = FastStepMDP(generic)
    out.set("loc", torch.ones(3, 1))
    out.set(("plant", "extra"), torch.arange(3.0))
    out.set("policy", TensorDict({"h": torch.zeros(3, 2)}, batch_size=[3]))
    a, b = fast(out.clone(False)), generic(out.clone(False))
    _same(a, b, "crafted")
    for res in (a, b):
        for key in ("plant", "ref", "attack", "policy", "controller"):
            assert res.get(key) is not out.get(key), key


def _torchrl_step_mdp(env):  # TorchRL's own _StepMDP of the env
    from torchrl.envs import TransformedEnv

    return TransformedEnv._step_mdp.fget(env)
