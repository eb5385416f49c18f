"""DDPG's faster parts do bit for bit what the TorchRL parts they replace do."""

from __future__ import annotations

import copy

import pytest
import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.objectives import SoftUpdate

from cps_bench.agents import ddpg as D
from cps_bench.agents.privileged import N_PRIVILEGED
from cps_bench.agents.training import make_train_env
from cps_bench.config.schema import load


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


@pytest.mark.parametrize("kind", [pytest.param("ou", marks=pytest.mark.slow), "gaussian"])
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


def _random_batch(n: int, g: torch.Generator, obs_dim: int, act_dim: int):
    from tensordict import TensorDict

    def nxt():
        return {
            "observation": torch.randn(n, obs_dim, generator=g),
            "privileged": torch.randn(n, N_PRIVILEGED, generator=g),
            "reward": torch.randn(n, 1, generator=g),
            "terminated": torch.rand(n, 1, generator=g) < 0.2,
            "done": torch.zeros(n, 1, dtype=torch.bool),
        }

    td = {
        "observation": torch.randn(n, obs_dim, generator=g),
        "privileged": torch.randn(n, N_PRIVILEGED, generator=g),
        UNIT: torch.rand(n, act_dim, generator=g) * 2 - 1,
        "next": nxt(),
    }
    return TensorDict(td, [n])


UNIT = D.UNIT_KEY


@pytest.mark.parametrize(
    "over", [[], ["algo.loss_function=smooth_l1", "algo.action_l2=0", "algo.critic=actor_obs"]]
)
def test_tensor_update_is_ddpg_update(over):
    """TensorUpdate (the trainer's step) gives ddpg_update's losses, parameters, target
    parameters and optimiser states bit for bit over a run of updates, actor every other one."""
    from cps_bench.envs.draws import seed_everything

    cfg = load(["controller=pid", "algo=ddpg", "train.num_envs=2", *over])
    algos = []
    for _ in range(2):
        seed_everything(0)
        algos.append(D.DDPG(cfg, make_train_env(cfg)))
    ref, ours = algos
    obs_dim = ref.env.observation_spec["observation"].shape[-1]
    gens = [torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)]
    for i in range(12):
        b_ref, b_ours = (_random_batch(64, g, obs_dim, 3) for g in gens)
        lr = D.ddpg_update(ref.loss_module, ref.optim_actor, ref.optim_critic, ref.target_updater,
                           b_ref, cfg.algo.max_grad_norm, update_actor=i % 2 == 0,
                           action_l2=cfg.algo.action_l2)  # fmt: skip
        lo = ours.step(ours.optim_actor, ours.optim_critic, ours.target_updater, b_ours,
                       update_actor=i % 2 == 0)  # fmt: skip
        assert torch.equal(lr.nan_to_num(7.0), lo.nan_to_num(7.0)), i
    moved = 0.0
    for name in ("actor_network_params", "value_network_params"):
        for tgt in (name, f"target_{name}"):
            a, b = getattr(ref.loss_module, tgt), getattr(ours.loss_module, tgt)
            for k, v in a.items(True, True):
                assert torch.equal(v, b.get(k)), (tgt, k)
    for k, v in ref.loss_module.actor_network_params.items(True, True):
        moved += float((v - ref.loss_module.target_actor_network_params.get(k)).abs().sum())
    assert moved > 1e-3  # the updates changed the actor (its target lags)
    for o in ("optim_actor", "optim_critic"):
        sa, sb = getattr(ref, o).state_dict()["state"], getattr(ours, o).state_dict()["state"]
        assert len(sa) == 6
        for i in sa:
            assert torch.equal(sa[i]["exp_avg_sq"], sb[i]["exp_avg_sq"])
