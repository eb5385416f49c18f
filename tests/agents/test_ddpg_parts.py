"""DDPG's faster parts do bit for bit what the TorchRL parts they replace do."""

from __future__ import annotations

import copy

import pytest
import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.objectives import SoftUpdate

from cps_bench.agents import ddpg as D
from cps_bench.config import load
from cps_bench.training import make_train_env


@pytest.fixture(scope="module")
def parts():
    cfg = load(["controller=pid", "algo=ddpg", "train.num_envs=2"])
    env = make_train_env(cfg)
    actor, critic, _ = D.make_ddpg_models(env, cfg.algo)
    return cfg, env, actor, critic


def _nudge(a, b):
    with torch.no_grad():
        for name in ("actor_network_params", "value_network_params"):
            pa, pb = getattr(a, name), getattr(b, name)
            for k, v in pa.items(True, True):
                r = torch.randn_like(v)
                v.data.add_(r)
                pb.get(k).data.add_(r)


def test_foreach_soft_update_is_soft_update(parts):
    cfg, _, actor, critic = parts
    ours, upd = D.make_loss(actor, critic, cfg.algo)
    ref = copy.deepcopy(ours)
    ref_upd = SoftUpdate(ref, tau=cfg.algo.tau)
    for _ in range(4):
        _nudge(ours, ref)
        upd.step()
        ref_upd.step()
    for name in ("target_actor_network_params", "target_value_network_params"):
        a, b = getattr(ours, name).flatten_keys(), getattr(ref, name).flatten_keys()
        assert set(a.keys()) == set(b.keys()) and len(a.keys()) == 6
        moved = 0.0
        for k in list(a.keys()):
            assert torch.equal(a[k], b[k]), k
            moved += float((a[k] - getattr(ours, name[7:]).flatten_keys()[k]).abs().sum())
        assert moved > 1.0  # the targets lag the (nudged) sources: the update did something


@pytest.mark.parametrize("kind", ["ou", "gaussian"])
def test_anneal_noise_is_step(parts, kind):
    cfg, env, actor, _ = parts
    algo = load(["controller=pid", "algo=ddpg", f"algo.noise={kind}"]).algo
    _, ours = D.make_exploration(env, actor, algo, 96_000)
    _, ref = D.make_exploration(env, actor, algo, 96_000)
    name = "eps" if kind == "ou" else "sigma"
    levels = []
    for frames in [320] * 250 + [7, 1, 0]:
        D.anneal_noise(ours, frames)
        ref.step(frames)
        assert torch.equal(getattr(ours, name), getattr(ref, name))
        levels.append(float(getattr(ours, name)))
    assert levels[0] < 1.0 and levels[-1] == pytest.approx(algo.noise_end)


def test_one_sample_per_round_draws_the_same_batches():
    data = torch.arange(5000.0).reshape(-1, 1)
    from tensordict import TensorDict

    def buf():
        b = TensorDictReplayBuffer(storage=LazyTensorStorage(10_000), batch_size=256)
        b.extend(TensorDict({"x": data}, [5000]))
        return b

    torch.manual_seed(3)
    one = D.make_replay_buffer(load(["algo=ddpg"]).algo)
    one.extend(TensorDict({"x": data}, [5000]))
    one = one.sample(256 * 8).split(256)
    torch.manual_seed(3)
    b = buf()
    each = [b.sample() for _ in range(8)]
    assert len(one) == 8
    for x, y in zip(one, each, strict=True):
        assert torch.equal(x["x"], y["x"])
