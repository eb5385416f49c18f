"""The environment's state is its state dict: a second env loaded with it continues identically."""

from __future__ import annotations

import copy
import pickle

import pytest
import torch
from tensordict import TensorDict

from cps_bench.config.schema import load
from cps_bench.controllers.assembly import make_env
from cps_bench.envs.state import BufferState, reset_mask

B = 4
MASKS = {  # step -> episodes restarted by a partial reset before that step
    7: [True, False, False, True],
    23: [False, True, False, False],
    41: [False, False, True, True],
    66: [True, True, False, False],
}
SETUPS = {
    "pid_extended_cusum": [
        "controller=pid",
        "controller.obs=extended",
        "controller.action_mode=log_increment",
        "detector=cusum",
        "detector.threshold=5.0",
        "detector.sigma=0.05",
    ],
    "mpc": ["controller=mpc", "algo=ddpg"],
    "adaptive": ["controller=adaptive"],
}


def _run(env, td, actions, start: int):
    """Step ``len(actions)`` times from ``td`` with the partial resets of MASKS; all outputs."""
    out = []
    for i, a in enumerate(actions):
        mask = MASKS.get(start + i)
        if mask is not None:
            td.set("_reset", torch.tensor(mask).unsqueeze(-1))
            td = env.reset(td)
            out.append(td.clone())
        td.set("action", a)
        step, td = env.step_and_maybe_reset(td)
        out.append(step.clone())
    return out, td


@pytest.mark.parametrize("setup", list(SETUPS))
def test_loaded_env_continues_identically_for_50_steps(setup):
    cfg = load([*SETUPS[setup], "channel=lossy"])
    attacks = ["drift", "noise", "dos", "fdi", "replay"]
    env = make_env(cfg, B, attacks=attacks, seed=3)
    torch.manual_seed(0)
    actions = [env.action_spec.rand() for _ in range(90)]
    td = env.reset()
    _, td = _run(env, td, actions[:30], 0)  # mid-episode, after a partial reset

    other = make_env(cfg, B, attacks=attacks, seed=99)  # another seed: the state must set it
    other.reset()
    other.load_state_dict(env.state_dict())
    ref, _ = _run(env, td.clone(), actions[30:80], 30)
    got, _ = _run(other, td.clone(), actions[30:80], 30)
    assert len(ref) == len(got) == 50 + 2  # 50 steps and two partial resets
    for a, b in zip(ref, got):
        assert set(a.keys(True, True)) == set(b.keys(True, True))
        for key in a.keys(True, True):
            assert torch.equal(a.get(key), b.get(key)), key
    # the runs did move: a fresh env with the same seed gives other values
    fresh = make_env(cfg, B, attacks=attacks, seed=3)
    alt, _ = _run(fresh, fresh.reset(), actions[30:80], 30)
    assert not torch.equal(alt[-1]["next", "y_meas"], ref[-1]["next", "y_meas"])


def test_state_dict_holds_plant_generator_and_controller_state():
    env = make_env(load(["controller=pid", "controller.obs=extended"]), B)
    keys = set(env.state_dict())
    for key in ("base_env.x", "base_env.k", "base_env._extra_state", "transforms.0.last_val"):
        assert key in keys, key
    ctrl = [k for k in keys if k.startswith("transforms.2.")]
    for name in ("u", "params", "integ", "features.last", "action_map.log_factor", "norm.sum"):
        assert f"transforms.2.{name}" in ctrl, name
    assert "transforms.3.integ" in keys  # the reward's integral


def test_loading_does_not_touch_tensors_handed_out():
    env = make_env(load(["controller=pid"]), B, seed=1)
    td = env.reset()
    y = td["plant", "y"].clone()
    other = make_env(load(["controller=pid"]), B, seed=2)
    other.rollout(5)
    env.load_state_dict(other.state_dict())
    assert torch.equal(td["plant", "y"], y)  # the reset output is the old buffer: unchanged
    assert torch.equal(env.base_env.st.x, other.base_env.st.x)


def test_buffer_state_is_the_module_buffers():
    m = torch.nn.Module()
    m.register_buffer("x", torch.zeros(2))
    st = BufferState(m)
    st.x = torch.ones(2)
    assert torch.equal(m.state_dict()["x"], torch.ones(2)) and m.x is st.x
    m.load_state_dict({"x": torch.full((2,), 3.0)})
    assert torch.equal(st.x, torch.full((2,), 3.0))


def test_reset_mask():
    assert torch.equal(reset_mask(None, 3), torch.ones(3, dtype=torch.bool))
    td = TensorDict({"_reset": torch.tensor([[True], [False]])}, batch_size=[2])
    assert torch.equal(reset_mask(td, 2), torch.tensor([True, False]))
    assert torch.equal(reset_mask(TensorDict({}, batch_size=[2]), 2), torch.tensor([True, True]))


def test_copies_keep_the_view_on_their_own_buffers():
    env = make_env(load(["controller=pid"]), B)
    env.reset()
    wrapper, channel = env.transform[2], env.transform[0]
    dup = copy.deepcopy(wrapper)
    assert dup.st.__dict__ is dup._buffers and dup.st.__dict__ is not wrapper._buffers
    dup.st.u = torch.full((B,), 7.0)
    assert torch.equal(dup.state_dict()["u"], torch.full((B,), 7.0))
    assert not torch.equal(wrapper.st.u, dup.st.u)
    back = pickle.loads(pickle.dumps(channel))
    assert back.st.__dict__ is back._buffers
