"""A learner of several seeds (seeds as a batch dimension) against each seed's learner of
its own (a set of one), seed by seed.

Each seed's learner collects one batch in its own env; the learner of the set gets the
batches side by side (group-major) and the seeds' generators; one update of each must give
the same parameters, losses, optimiser state and target networks (to float32 rounding: a
batched matmul of several seeds sums in another order).
"""

from __future__ import annotations

import dataclasses

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from cps_bench.agents.common import deterministic_policy
from cps_bench.agents.ddpg import DDPG, ReplayBuffer, make_ddpg_models
from cps_bench.agents.loop import make_collector
from cps_bench.agents.ppo import PPO, make_ppo_models
from cps_bench.agents.stacked import (
    SeedGenerators,
    clip_grad_norm_per_seed,
    group_norm_states,
    linear_params,
    normalise_groups,
    stacked_mlp,
)
from cps_bench.agents.training import make_train_env
from cps_bench.config.schema import load
from cps_bench.controllers.base import RunningNorm, controller_of
from cps_bench.envs.draws import seed_everything

SEEDS = [0, 1, 2]
TOL = dict(rtol=1e-5, atol=1e-6)


def _cfg(algo: str, ctrl: str = "pid", *extra: str):
    return load([f"controller={ctrl}", f"algo={algo}", "debug=smoke", *extra])


def _grouped(cfg, S: int = len(SEEDS)):
    """The grouped training env of ``SEEDS[:S]``."""
    return make_train_env(cfg, seeds=SEEDS[:S])


def _ones(cfg, algorithm):
    """Each seed's learner of its own (a set of one) on its own training env."""
    out = []
    for s in SEEDS:
        cfg_s = dataclasses.replace(cfg, seed=s)
        out.append(algorithm(cfg_s, make_train_env(cfg_s), [s]))
    return out


def _collect(learner) -> TensorDict:
    """One batch of a seed's learner in its own env, with its own policy."""
    fpb = learner.algo.frames_per_batch
    collector = make_collector(learner.env, learner.policy, fpb, 100 * fpb)
    data = next(iter(collector)).clone()
    collector.shutdown()
    return data


class _GroupNorm(torch.nn.Module):
    """A grouped observation norm: the single norms' statistics stacked."""

    def __init__(self, norms: list[RunningNorm]):
        super().__init__()
        for name in ("count", "sum", "sum_sq"):
            self.register_buffer(name, torch.stack([getattr(n, name) for n in norms]))
        self.eps, self.clip = norms[0].eps, norms[0].clip


class _Wrapper:
    def __init__(self, norm):
        self.norm = norm

    def freeze_norm(self, frozen: bool = True) -> None:
        pass


def _prepared(cfg, algorithm):
    ones = _ones(cfg, algorithm)
    data = [_collect(one) for one in ones]
    stacked = algorithm(cfg, _grouped(cfg), SEEDS)
    stacked.wrapper = _Wrapper(_GroupNorm([one.wrapper.norm for one in ones]))
    # a different stream per seed from here on, the same in the set and in the seed's own
    rngs = [torch.Generator().manual_seed(100 + k).get_state() for k in range(len(SEEDS))]
    stacked.gens.load_state_dict(rngs)
    for one, rng in zip(ones, rngs):
        one.gens.load_state_dict([rng])
    return ones, data, stacked


def _adam_state(opt, params, k=0):
    out = []
    for p in params:
        st = opt.state[p]
        for name in ("exp_avg", "exp_avg_sq"):
            out.append(st[name][k])
    return out


def _close(a: list, b: list) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        torch.testing.assert_close(x.detach(), y.detach(), **TOL)


# --------------------------------------------------------------------------- PPO


@pytest.mark.parametrize("ctrl", ["pid", "mpc"])
def test_ppo_initial_parameters_are_each_seeds_networks(ctrl):
    """Seed k starts from the TorchRL networks ``seed_everything(k)`` gives, in a set and alone."""
    cfg = _cfg("ppo", ctrl)
    env = _grouped(cfg)
    stacked = PPO(cfg, env, SEEDS)
    for k, (seed, one) in enumerate(zip(SEEDS, _ones(cfg, PPO))):
        seed_everything(seed)
        actor, critic, loc_net = make_ppo_models(env, cfg.algo)
        scale = actor.module[0].module[1].state_independent_scale
        want = [*linear_params(loc_net), scale, *linear_params(critic.module)]
        for p, q, r in zip(stacked.params, one.params, want, strict=True):
            assert torch.equal(p[k], r) and torch.equal(q[0], r)
    # and different seeds start from different networks
    assert not torch.equal(stacked.actor[0][0], stacked.actor[0][1])


@pytest.mark.parametrize(
    "over",
    [[], pytest.param(["algo.critic=actor_obs", "algo.anneal_lr=false"], marks=pytest.mark.slow)],
)
def test_stacked_ppo_update_is_each_seeds_update(over):
    cfg = _cfg("ppo", "pid", *over)
    ones, data, stacked = _prepared(cfg, PPO)
    expect = [one.update(d.clone(), iteration=1, frames=2400)[0] for one, d in zip(ones, data)]
    got = stacked.update(torch.cat([d.clone() for d in data]), iteration=1, frames=2400)
    assert stacked.lr == ones[0].lr
    assert (stacked.lr < cfg.algo.lr) == cfg.algo.anneal_lr
    for k, one in enumerate(ones):
        assert set(got[k]) == set(expect[k])
        for name in expect[k]:
            torch.testing.assert_close(got[k][name], expect[k][name], rtol=1e-4, atol=1e-6)
        _close([p[k] for p in stacked.params], [p[0] for p in one.params])
        _close(_adam_state(stacked.optimizer, stacked.params, k), _adam_state(one.optimizer, one.params))  # fmt: skip
        # each seed's generator drew what the seed's own drew (the permutations)
        assert torch.equal(stacked.gens.state_dict()[k], one.gens.state_dict()[0])


def test_stacked_ppo_collection_policy_is_each_seeds_policy():
    cfg = _cfg("ppo")
    ones, data, stacked = _prepared(cfg, PPO)
    obs = torch.cat([d["observation"][:, 0] for d in data])  # [S*N, d]
    got = stacked.policy(TensorDict(observation=obs, batch_size=[obs.shape[0]]))
    N = cfg.train.num_envs
    for k, one in enumerate(ones):
        want = one.policy(TensorDict(observation=obs[k * N : (k + 1) * N], batch_size=[N]))
        for key in ("action_latent", "action_latent_log_prob", "action"):
            torch.testing.assert_close(got[key][k * N : (k + 1) * N], want[key], **TOL)


@pytest.mark.parametrize("algo", ["ppo", "ddpg"])
def test_stacked_deterministic_policy_is_each_seeds_policy(algo):
    cfg = _cfg(algo)
    cls = PPO if algo == "ppo" else DDPG
    stacked = cls(cfg, _grouped(cfg), SEEDS)
    with torch.no_grad():  # some training so the actors are not near zero
        for p in stacked.actor_params():
            p.add_(0.3 * torch.randn_like(p))
    E = 5
    obs = torch.randn(len(SEEDS) * E, stacked.actor_params()[0].shape[-1])
    policy = stacked.deterministic_policy()
    with torch.no_grad():
        got = policy(TensorDict(observation=obs, batch_size=[obs.shape[0]]))["action"]
        for k in range(len(SEEDS)):
            td = TensorDict(observation=obs[k * E : (k + 1) * E], batch_size=[E])
            want = stacked.seed_policy(k)(td)["action"]
            torch.testing.assert_close(got[k * E : (k + 1) * E], want, **TOL)
    # an untrained set: seed k's policy is exactly the one of the seed's own learner
    fresh = cls(cfg, _grouped(cfg), SEEDS)
    for k, one in enumerate(_ones(cfg, cls)):
        a, b = fresh.seed_policy(k).module.state_dict(), one.seed_policy(0).module.state_dict()
        assert set(a) == set(b) and all(torch.equal(a[n], b[n]) for n in b)
    assert isinstance(stacked.seed_policy(0), type(deterministic_policy(torch.nn.Identity(), stacked.low, stacked.high)))  # fmt: skip


def test_one_seed_runs_the_linear_layers_kernels():
    """A set of one computes what TorchRL's MLP computes bit for bit, forward and backward:
    the batched matmul of one seed sums the first layer's weight gradient in another order
    (seen for inputs of 4 to 11 features), which a run carries into every later update."""
    from cps_bench.agents.common import make_mlp
    from cps_bench.agents.stacked import stack_mlps

    g = torch.Generator().manual_seed(0)
    for dim in (5, 11, 16):
        mlp = make_mlp(dim, 1, [64, 64], "tanh")
        params = stack_mlps([mlp])
        x = torch.randn(300, dim, generator=g)
        ref = mlp(x)
        ours = stacked_mlp(x.unsqueeze(0), params, torch.tanh)[0]
        assert torch.equal(ours, ref)
        ref.square().mean().backward()
        ours.square().mean().backward()
        for p, q in zip(params, linear_params(mlp), strict=True):
            assert torch.equal(p.grad[0], q.grad), dim


# --------------------------------------------------------------------------- DDPG


def _ddpg_nets(learner):
    return [learner.actor, learner.critic, learner.target_actor, learner.target_critic]


def test_ddpg_initial_parameters_are_each_seeds_networks():
    cfg = _cfg("ddpg")
    env = _grouped(cfg)
    stacked = DDPG(cfg, env, SEEDS)
    for k, seed in enumerate(SEEDS):
        seed_everything(seed)
        _, critic, mlp = make_ddpg_models(env, cfg.algo)
        for mine, want in ((stacked.actor, mlp), (stacked.target_actor, mlp),
                           (stacked.critic, critic.module), (stacked.target_critic, critic.module)):  # fmt: skip
            assert all(torch.equal(p[k], q) for p, q in zip(mine, linear_params(want), strict=True))


@pytest.mark.parametrize(
    "over",
    [
        [],
        ["algo.obs_norm=stored", "algo.noise=gaussian", "algo.critic=actor_obs"],
        ["algo.policy_delay=2", "algo.loss_function=smooth_l1", "algo.action_l2=0"],
    ],
)
def test_stacked_ddpg_update_is_each_seeds_update(over):
    cfg = _cfg("ddpg", "pid", *over)
    ones, data, stacked = _prepared(cfg, DDPG)
    warm = cfg.algo.warmup_frames
    expect = [one.update(d.clone(), iteration=5, frames=warm)[0] for one, d in zip(ones, data)]
    got = stacked.update(torch.cat([d.clone() for d in data]), iteration=5, frames=warm)
    assert float(stacked.noise.eps if hasattr(stacked.noise, "eps") else stacked.noise.sigma) < 1
    for k, one in enumerate(ones):
        assert set(got[k]) == set(expect[k])
        for name in expect[k]:
            torch.testing.assert_close(got[k][name], expect[k][name], rtol=1e-4, atol=1e-6)
        for mine, theirs in zip(_ddpg_nets(stacked), _ddpg_nets(one)):
            _close([p[k] for p in mine], [p[0] for p in theirs])
        _close(_adam_state(stacked.optim_actor, stacked.actor, k), _adam_state(one.optim_actor, one.actor))  # fmt: skip
        _close(_adam_state(stacked.optim_critic, stacked.critic, k), _adam_state(one.optim_critic, one.critic))  # fmt: skip
    assert stacked.n_updates == ones[0].n_updates == cfg.algo.updates_per_batch


def test_stacked_ddpg_collection_policy_is_each_seeds_policy():
    """Two steps of the exploration policy (the OU state carried), reset rows included."""
    cfg = _cfg("ddpg")
    ones, data, stacked = _prepared(cfg, DDPG)
    N, S = cfg.train.num_envs, len(SEEDS)
    obs = torch.cat([d["observation"][:, :2] for d in data])  # [S*N, 2, d]
    init = torch.zeros(S * N, 1, dtype=torch.bool)
    td = TensorDict(observation=obs[:, 0], is_init=init | True, batch_size=[S * N])
    out1 = stacked.policy(td.clone())
    td2 = out1.clone().set("observation", obs[:, 1]).set("is_init", init.index_fill(0, torch.tensor([1]), True))  # fmt: skip
    out2 = stacked.policy(td2)
    for k, one in enumerate(ones):
        rows = slice(k * N, (k + 1) * N)
        w1 = one.policy(td[rows].clone())
        w2 = one.policy(w1.clone().set("observation", obs[rows, 1]).set("is_init", td2["is_init"][rows]))  # fmt: skip
        for key in ("action_unit", "action", "_ou_prev_noise", "_ou_steps"):
            torch.testing.assert_close(out1[key][rows], w1[key], **TOL)
            torch.testing.assert_close(out2[key][rows], w2[key], **TOL)


# --------------------------------------------------------------------------- parts


def test_clip_grad_norm_per_seed_is_clip_grad_norm_of_each_seed():
    g = torch.Generator().manual_seed(0)
    params = [torch.randn(3, 4, 5, generator=g, requires_grad=True) for _ in range(2)]
    for p in params:
        p.grad = torch.randn(p.shape, generator=g) * (1 + torch.arange(3.0)).view(3, 1, 1)
    singles = [[p.detach()[k].clone().requires_grad_() for p in params] for k in range(3)]
    for k, ps in enumerate(singles):
        for p, q in zip(ps, params):
            p.grad = q.grad[k].clone()
    norms = clip_grad_norm_per_seed(params, 3.0)
    for k, ps in enumerate(singles):
        n = torch.nn.utils.clip_grad_norm_(ps, 3.0)
        torch.testing.assert_close(norms[k], n)
        for p, q in zip(ps, params):
            torch.testing.assert_close(q.grad[k], p.grad)


def test_group_norm_normalise_is_running_norm_of_each_group():
    g = torch.Generator().manual_seed(1)
    norms = []
    for k in range(3):
        n = RunningNorm(4)
        n.update(torch.randn(4, 50, generator=g) * (k + 1) + k)
        norms.append(n)
    wrapper = _Wrapper(_GroupNorm(norms))
    raw = torch.randn(3, 7, 6, generator=g) * 5
    out = normalise_groups(wrapper, raw)
    for k, n in enumerate(norms):
        want = torch.cat((n.normalise(raw[k, :, :4].T).T, raw[k, :, 4:]), -1)
        torch.testing.assert_close(out[k], want, rtol=0, atol=0)
        assert all(torch.equal(v, n.state_dict()[key]) for key, v in group_norm_states(wrapper, 3)[k].items())  # fmt: skip


def test_normalise_groups_with_the_grouped_envs_norm():
    """On the grouped env's own norm (``GroupedRunningNorm``) after a few steps: each group's
    samples normalised as that seed's single-seed env's norm normalises them."""
    cfg = _cfg("ddpg")
    grouped = _grouped(cfg)
    singles = [make_train_env(dataclasses.replace(cfg, seed=s)) for s in SEEDS]
    n_act = grouped.action_spec.shape[-1]
    grouped.reset()
    for env in singles:
        env.reset()
    for _ in range(3):
        a = torch.zeros(len(SEEDS) * cfg.train.num_envs, n_act)
        grouped.step(grouped.reset().set("action", a))
        for env in singles:
            env.step(env.reset().set("action", a[: cfg.train.num_envs]))
    wrapper = controller_of(grouped)
    raw = torch.randn(len(SEEDS), 9, wrapper.obs_dim) * 3
    out = normalise_groups(wrapper, raw)
    states = group_norm_states(wrapper, len(SEEDS))
    for k, env in enumerate(singles):
        single = controller_of(env)
        assert all(torch.equal(states[k][n], v) for n, v in single.norm.state_dict().items())
        torch.testing.assert_close(out[k], single.normalise_raw(raw[k]), rtol=0, atol=0)


def test_replay_writes_and_samples_as_torchrl():
    """The learner's storage is TorchRL's ``LazyTensorStorage`` and uniform sampler per seed:
    the same rows written (round-robin, wrapping around) and the same indices drawn, every
    batch of a round in one draw as the learner samples them."""
    algo = load(["algo=ddpg", "algo.buffer_size=50", "algo.batch_size=8"]).algo
    S = 2
    rb = ReplayBuffer(algo.buffer_size)
    singles = [
        TensorDictReplayBuffer(storage=LazyTensorStorage(algo.buffer_size)) for _ in range(S)
    ]
    gens = SeedGenerators([torch.manual_seed(7 + k).get_state() for k in range(S)])
    for step in range(4):  # 4 x 20 rows: wraps around the 50 slots
        x = torch.arange(S * 20.0).reshape(S, 20, 1) + 100 * step
        rb.extend({"x": x})
        for k, b in enumerate(singles):
            b.extend(TensorDict(x=x[k], batch_size=[20]))
    got = rb.sample(gens, 3 * 10)["x"]
    for k, b in enumerate(singles):
        torch.set_rng_state(torch.manual_seed(7 + k).get_state())
        assert torch.equal(got[k], b.sample(30)["x"])
    # one sample of a round's batches draws the batches one sample each would
    torch.manual_seed(3)
    one = singles[0].sample(8 * 3).split(8)
    torch.manual_seed(3)
    each = [singles[0].sample(8) for _ in range(3)]
    assert all(torch.equal(x["x"], y["x"]) for x, y in zip(one, each, strict=True))
