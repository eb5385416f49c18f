"""The environment's fast step gives what TorchRL's transform step gives.

For a range of configurations, two environments of the same seed are stepped with the same
actions over episodes with partial resets: one with the fast step (``CPSEnv.fast_chain``)
and the fast move to the next root (``FastStepMDP``), one with ``TransformedEnv``'s step and
TorchRL's ``_StepMDP`` (``shortcuts = False``). Every entry of every step's output, the
keys and their order, the state dict after the run and the controller's compute counters
must be the same; configurations the fast step does not cover must keep the generic step.
"""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import Transform

from cps_bench.config.schema import load
from cps_bench.controllers.assembly import fast_chain, make_env
from cps_bench.controllers.base import ControllerWrapper, controller_of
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
}


def _pair(overrides, **kwargs):
    cfg = load(["episode.steps=30", *overrides])
    attacks = kwargs.pop("attacks", list(cfg.train.attacks))
    fast = make_env(cfg, B, attacks=attacks, **kwargs)
    slow = make_env(cfg, B, attacks=attacks, **kwargs)
    slow.shortcuts = False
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
def test_fast_step_equals_the_transform_step(name):
    cfg, fast, slow = _pair(CASES[name])
    assert fast.fast_chain is not None, f"{name}: expected the fast step"
    _run(cfg, fast, slow, 75)


def test_fast_step_with_a_seed_set_and_scenario_groups():
    cfg = load(["episode.steps=30", "channel=lossy"])
    fast = make_env(cfg, 3, seeds=[0, 1], attacks=list(cfg.train.attacks))
    slow = make_env(cfg, 3, seeds=[0, 1], attacks=list(cfg.train.attacks))
    slow.shortcuts = False
    global B
    B, old = 6, B
    try:
        _run(cfg, fast, slow, 70)
    finally:
        B = old


@pytest.mark.parametrize("critic", ["actor_obs", "privileged"])
def test_fast_step_of_the_training_env(critic):
    """``make_train_env`` appends ``RewardSum`` (and ``PrivilegedInfo``): run after the fast step."""
    from cps_bench.agents.training import make_train_env

    cfg = load(
        [
            "algo=ppo",
            "episode.steps=30",
            "channel=lossy",
            "train.num_envs=6",
            f"algo.critic={critic}",
        ]
    )
    fast, slow = make_train_env(cfg), make_train_env(cfg)
    slow.shortcuts = False
    assert fast._fast_plan() is not None and len(fast._fast_plan()[1]) == 1 + (
        critic != "actor_obs"
    )
    _run(cfg, fast, slow, 70)


def test_fast_step_with_scenario_groups():
    cfg = load(["episode.steps=30", "channel=lossy"])
    groups = [load([f"attack={a}"]).attack for a in ("noise", "dos")]
    kw = dict(seeds=[3, 4], attacks=None, attack_groups=groups)
    fast, slow = make_env(cfg, 3, **kw), make_env(cfg, 3, **kw)
    slow.shortcuts = False
    assert fast.fast_chain is not None
    _run(cfg, fast, slow, 70)


@pytest.mark.parametrize(
    "overrides, kwargs",
    [
        (["detector=cusum"], {"detector": {"threshold": 1.0, "sigma": 1.0}}),
        (["controller=mpc", "controller.oracle=true"], {}),
        ([], {"controller": False}),
    ],
    ids=["detector", "oracle", "no controller"],
)
def test_fast_step_mdp_on_the_transform_step(overrides, kwargs):
    """Chains without the fast step still move to the next root through FastStepMDP."""
    cfg, fast, slow = _pair(overrides, **kwargs)
    assert fast.fast_chain is None and fast.fast_step_mdp
    _run(cfg, fast, slow, 40)


def test_chains_the_fast_step_does_not_cover_keep_the_transform_step():
    cfg = load(["episode.steps=30", "detector=cusum"])
    env = make_env(cfg, 2, detector={"threshold": 1.0, "sigma": 1.0})
    assert env.fast_chain is None  # a detector in the chain
    oracle = make_env(load(["controller=mpc", "controller.oracle=true"]), 2)
    assert oracle.fast_chain is None  # the oracle reads the true output
    bare = make_env(load([]), 2, controller=False)
    assert bare.fast_chain is None
    env = make_env(load([]), 2)
    assert fast_chain(env.base_env, list(env.transform)) is not None

    class Custom(type(env.transform[2])):
        def _call(self, next_tensordict):
            return super()._call(next_tensordict)

    env.transform[2].__class__ = Custom
    assert fast_chain(env.base_env, list(env.transform)) is None
    env = make_env(load([]), 2)
    env.append_transform(Inverse(in_keys_inv=["action"], out_keys_inv=["action"]))
    assert env.fast_chain is not None and env._fast_plan() is None  # an inverse path after it


class Inverse(Transform):
    def _inv_apply_transform(self, action):
        return action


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

    from cps_bench.envs.state import FastStepMDP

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
