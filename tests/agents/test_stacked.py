"""Stacked learners (seeds as a batch dimension) against the single-seed learners, seed by seed.

Each single-seed learner collects one batch in its own env; the stacked learner gets the
batches side by side (group-major) and the seeds' RNG states; one update of each must give
the same parameters, losses, optimiser state and target networks (to float32 rounding: a
batched matmul sums in another order).
"""

from __future__ import annotations

import dataclasses

import pytest
import torch
from tensordict import TensorDict

from cps_bench.agents.common import deterministic_policy
from cps_bench.agents.ddpg import DDPG
from cps_bench.agents.ddpg_stacked import StackedDDPG, StackedReplay
from cps_bench.agents.loop import make_collector
from cps_bench.agents.ppo import PPO
from cps_bench.agents.ppo_stacked import StackedPPO
from cps_bench.agents.stacked import (
    SeedGenerators,
    build_single,
    clip_grad_norm_per_seed,
    group_norm_states,
    linear_layers,
    normalise_groups,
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
    """The grouped training env of ``SEEDS[:S]`` (the stacked learner reads its specs)."""
    return make_train_env(cfg, seeds=SEEDS[:S])


def _singles(cfg, algorithm):
    return [build_single(cfg, s, algorithm, make_train_env) for s in SEEDS]


def _collect(single) -> TensorDict:
    """One batch of the single-seed learner in its own env, with its own policy."""
    torch.set_rng_state(single.rng)
    algo = single.algo
    collector = make_collector(
        algo.env,
        algo.policy,
        single.cfg.algo.frames_per_batch,
        100 * single.cfg.algo.frames_per_batch,
    )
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


def _prepared(cfg, algorithm, stacked_cls):
    singles = _singles(cfg, algorithm)
    data = [_collect(s) for s in singles]
    stacked = stacked_cls(cfg, _grouped(cfg), singles)
    stacked.wrapper = _Wrapper(_GroupNorm([controller_norm(s.algo) for s in singles]))
    rngs = [torch.get_rng_state() for _ in SEEDS]
    for k in range(len(SEEDS)):  # a different stream per seed, from here on
        torch.manual_seed(100 + k)
        rngs[k] = torch.get_rng_state()
    stacked.gens.load_state_dict(rngs)
    return singles, data, stacked, rngs


def controller_norm(algo) -> RunningNorm:
    return algo.wrapper.norm


def _adam_state(opt, params, k=None):
    out = []
    for p in params:
        st = opt.state[p]
        for name in ("exp_avg", "exp_avg_sq"):
            out.append(st[name] if k is None else st[name][k])
    return out


def _close(a: list, b: list) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        torch.testing.assert_close(x.detach(), y.detach(), **TOL)


# --------------------------------------------------------------------------- PPO


def _ppo_single_params(algo: PPO) -> list[torch.Tensor]:
    lin = [t for m in linear_layers(algo.loc_net) for t in (m.weight, m.bias)]
    scale = algo.actor.module[0].module[1].state_independent_scale
    crit = [t for m in linear_layers(algo.loss_module.critic_network.module) for t in (m.weight, m.bias)]  # fmt: skip
    return [*lin, scale, *crit]


@pytest.mark.parametrize("ctrl", ["pid", "mpc"])
def test_stacked_ppo_initial_parameters_are_the_single_seed_ones(ctrl):
    cfg = _cfg("ppo", ctrl)
    stacked = StackedPPO(cfg, _grouped(cfg), _singles(cfg, PPO))
    for k, seed in enumerate(SEEDS):
        seed_everything(seed)  # the single-seed run's own construction (train_loop)
        cfg_k = load([f"controller={ctrl}", "algo=ppo", "debug=smoke", f"seed={seed}"])
        single = PPO(cfg_k, make_train_env(cfg_k))
        for p, q in zip(stacked.params, _ppo_single_params(single), strict=True):
            assert torch.equal(p[k], q)
    # and different seeds start from different networks
    assert not torch.equal(stacked.actor[0][0], stacked.actor[0][1])


@pytest.mark.parametrize(
    "over",
    [[], pytest.param(["algo.critic=actor_obs", "algo.anneal_lr=false"], marks=pytest.mark.slow)],
)
def test_stacked_ppo_update_is_each_seeds_update(over):
    cfg = _cfg("ppo", "pid", *over)
    singles, data, stacked, rngs = _prepared(cfg, PPO, StackedPPO)
    expect = []
    for s, d, rng in zip(singles, data, rngs):
        torch.set_rng_state(rng)  # the permutations of seed k
        expect.append(s.algo.update(d.clone(), iteration=1, frames=2400))
    got = stacked.update(torch.cat([d.clone() for d in data]), iteration=1, frames=2400)
    assert stacked.lr == singles[0].algo.lr
    assert (stacked.lr < cfg.algo.lr) == cfg.algo.anneal_lr
    for k, s in enumerate(singles):
        assert set(got[k]) == set(expect[k])
        for name in expect[k]:
            torch.testing.assert_close(got[k][name], expect[k][name], rtol=1e-4, atol=1e-6)
        single = _ppo_single_params(s.algo)
        _close([p[k] for p in stacked.params], single)
        _close(_adam_state(stacked.optimizer, stacked.params, k), _adam_state(s.algo.optimizer, single))  # fmt: skip
    # each seed's generator is where the global one was after that seed's update
    for k in range(len(SEEDS)):
        torch.set_rng_state(rngs[k])
        s_after = [torch.randperm(cfg.algo.frames_per_batch) for _ in range(cfg.algo.epochs)]
        assert s_after and torch.equal(stacked.gens.state_dict()[k], torch.get_rng_state())


def test_stacked_ppo_collection_policy_is_each_seeds_policy():
    cfg = _cfg("ppo")
    singles, data, stacked, rngs = _prepared(cfg, PPO, StackedPPO)
    obs = torch.cat([d["observation"][:, 0] for d in data])  # [S*N, d]
    got = stacked.policy(TensorDict(observation=obs, batch_size=[obs.shape[0]]))
    N = cfg.train.num_envs
    for k, s in enumerate(singles):
        torch.set_rng_state(rngs[k])
        want = s.algo.policy(TensorDict(observation=obs[k * N : (k + 1) * N], batch_size=[N]))
        for key in ("action_latent", "action_latent_log_prob", "action"):
            torch.testing.assert_close(got[key][k * N : (k + 1) * N], want[key], **TOL)


@pytest.mark.parametrize("algo", ["ppo", "ddpg"])
def test_stacked_deterministic_policy_is_each_seeds_policy(algo):
    cfg = _cfg(algo)
    cls, stk = (PPO, StackedPPO) if algo == "ppo" else (DDPG, StackedDDPG)
    singles = _singles(cfg, cls)
    stacked = stk(cfg, _grouped(cfg), singles)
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
    # seed_policy(k) is the single-seed form of policy.pt
    single = singles[0].algo.deterministic_policy()
    assert set(stacked.seed_policy(0).module.state_dict()) == set(single.module.state_dict())
    # an untrained stack: seed k's policy is exactly the single-seed one
    fresh = stk(cfg, _grouped(cfg), _singles(cfg, cls))
    for k, s in enumerate(_singles(cfg, cls)):
        a, b = fresh.seed_policy(k).module.state_dict(), s.algo.deterministic_policy().module.state_dict()  # fmt: skip
        assert all(torch.equal(a[n], b[n]) for n in b)
    assert isinstance(stacked.seed_policy(0), type(deterministic_policy(torch.nn.Identity(), stacked.low, stacked.high)))  # fmt: skip


# --------------------------------------------------------------------------- DDPG


def _ddpg_nets(step):
    return [step.actor, step.critic, step.target_actor, step.target_critic]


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
    singles, data, stacked, rngs = _prepared(cfg, DDPG, StackedDDPG)
    warm = cfg.algo.warmup_frames
    expect = []
    for s, d, rng in zip(singles, data, rngs):
        torch.set_rng_state(rng)  # the replay indices of seed k
        expect.append(s.algo.update(d.clone(), iteration=5, frames=warm))
    got = stacked.update(torch.cat([d.clone() for d in data]), iteration=5, frames=warm)
    assert float(stacked.noise.eps if hasattr(stacked.noise, "eps") else stacked.noise.sigma) < 1
    for k, s in enumerate(singles):
        assert set(got[k]) == set(expect[k])
        for name in expect[k]:
            torch.testing.assert_close(got[k][name], expect[k][name], rtol=1e-4, atol=1e-6)
        for mine, theirs in zip(
            [stacked.actor, stacked.critic, stacked.target_actor, stacked.target_critic],
            _ddpg_nets(s.algo.step),
        ):
            _close([p[k] for p in mine], theirs)
        _close(_adam_state(stacked.optim_actor, stacked.actor, k), _adam_state(s.algo.optim_actor, s.algo.step.actor))  # fmt: skip
        _close(_adam_state(stacked.optim_critic, stacked.critic, k), _adam_state(s.algo.optim_critic, s.algo.step.critic))  # fmt: skip
    assert stacked.n_updates == singles[0].algo.n_updates == cfg.algo.updates_per_batch


def test_stacked_ddpg_collection_policy_is_each_seeds_policy():
    """Two steps of the exploration policy (the OU state carried), reset rows included."""
    cfg = _cfg("ddpg")
    singles, data, stacked, rngs = _prepared(cfg, DDPG, StackedDDPG)
    N, S = cfg.train.num_envs, len(SEEDS)
    obs = torch.cat([d["observation"][:, :2] for d in data])  # [S*N, 2, d]
    init = torch.zeros(S * N, 1, dtype=torch.bool)
    td = TensorDict(observation=obs[:, 0], is_init=init | True, batch_size=[S * N])
    out1 = stacked.policy(td.clone())
    td2 = out1.clone().set("observation", obs[:, 1]).set("is_init", init.index_fill(0, torch.tensor([1]), True))  # fmt: skip
    out2 = stacked.policy(td2)
    for k, s in enumerate(singles):
        torch.set_rng_state(rngs[k])
        rows = slice(k * N, (k + 1) * N)
        w1 = s.algo.policy(td[rows].clone())
        w2 = s.algo.policy(w1.clone().set("observation", obs[rows, 1]).set("is_init", td2["is_init"][rows]))  # fmt: skip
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


def test_stacked_replay_writes_and_samples_as_torchrl():
    from cps_bench.agents.ddpg import make_replay_buffer

    algo = load(["algo=ddpg", "algo.buffer_size=50", "algo.batch_size=8"]).algo
    S = 2
    rb = StackedReplay(algo.buffer_size)
    singles = [make_replay_buffer(algo) for _ in range(S)]
    gens = SeedGenerators([torch.manual_seed(7 + k).get_state() for k in range(S)])
    for step in range(4):  # 4 x 20 rows: wraps around the 50 slots
        x = torch.arange(S * 20.0).reshape(S, 20, 1) + 100 * step
        rb.extend({"x": x})
        for k, b in enumerate(singles):
            b.extend(TensorDict(x=x[k], batch_size=[20]))
    got = rb.sample(gens, 30)["x"]
    for k, b in enumerate(singles):
        torch.set_rng_state(torch.manual_seed(7 + k).get_state())
        assert torch.equal(got[k], b.sample(30)["x"])
