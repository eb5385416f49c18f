"""train_seeds: a seed set trained in one process, against each seed's own run.

A single seed's run (``train``) is the set of one seed (tests/agents/test_one_seed_pins.py
holds it to the single-seed learner it replaced, bit for bit). A set of several seeds
follows each seed's own run to float32 rounding, writes one ``policy.pt`` per seed in the
format of a single seed's, per-seed curves, and resumes from its checkpoint bit for bit.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch
from tensordict import TensorDict

from cps_bench.agents import loop
from cps_bench.agents.common import atomic_save
from cps_bench.agents.training import load_policy, make_train_env, train, train_seeds
from cps_bench.config.schema import load

TIMING = ("per_s",)


def _cfg(algo: str, *extra: str):
    return load(["controller=pid", f"algo={algo}", "debug=smoke", *extra])


def _curves(res) -> dict:
    return {k: v for k, v in res.curves.items() if not any(t in k for t in TIMING)}


def _actor(policy) -> dict:
    return {k: v.detach().clone() for k, v in policy.module.state_dict().items()}


@pytest.mark.parametrize("algo", ["ppo", pytest.param("ddpg", marks=pytest.mark.slow)])
def test_a_seed_set_is_its_single_seed_runs(tmp_path, algo):
    """Two seeds as a set against the two single-seed runs: the same runs to float32
    rounding (the batched matmuls and per-seed reductions sum in another order, and those
    differences are carried through the run); the curves agree to 1e-4. Seeds 0 and 2: a
    member indexed by its position instead of its seed would differ."""
    torch.set_num_threads(1)
    cfg, seeds = _cfg(algo, "train.total_frames=2400"), [0, 2]
    results = train_seeds(cfg, seeds, [tmp_path / f"set{s}" for s in seeds])
    for s, got in zip(seeds, results):
        single = train(dataclasses.replace(cfg, seed=s), job_dir=tmp_path / f"single{s}")
        a, b = _actor(got.policy), _actor(single.policy)
        for k in b:
            torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-6)
        for k, v in single.norm_state.items():
            torch.testing.assert_close(got.norm_state[k], v, rtol=1e-5, atol=1e-8)
        c1, c2 = _curves(got), _curves(single)
        assert set(c1) == set(c2)
        for name in c2:
            assert [x for x, _ in c1[name]] == [x for x, _ in c2[name]]
            v1, v2 = (torch.tensor([y for _, y in c[name]]) for c in (c1, c2))
            torch.testing.assert_close(v1, v2, rtol=1e-4, atol=1e-6)


@pytest.fixture(scope="module")
def seed_set(tmp_path_factory):
    """A smoke set of 3 seeds (PPO)."""
    torch.set_num_threads(1)
    cfg = _cfg("ppo")
    root = tmp_path_factory.mktemp("set")
    dirs = [root / f"s{k}" for k in (0, 1, 2)]
    res = train_seeds(cfg, [0, 1, 2], dirs)
    return cfg, dirs, res


def test_seed_set_writes_a_single_seed_policy_per_seed(seed_set):
    cfg, dirs, results = seed_set
    env = make_train_env(cfg)
    obs = env.reset()["observation"]
    actions = []
    for k, (d, res) in enumerate(zip(dirs, results)):
        assert res.policy_path == d / "policy.pt" and res.frames == cfg.train.total_frames
        assert res.train_time_s > 0 and res.train_cpu_s > 0 and res.cpu_pct >= 0
        blob = torch.load(res.policy_path, weights_only=True)
        assert blob["algo"] == "ppo" and blob["controller"] == "pid"
        policy, norm = load_policy(res.policy_path, dataclasses.replace(cfg, seed=k))
        assert set(norm) == {"count", "sum", "sum_sq"} and norm["count"] > 0
        td = TensorDict(observation=obs, batch_size=obs.shape[:1])
        with torch.no_grad():
            a = policy(td.clone())["action"]
            torch.testing.assert_close(a, res.policy(td.clone())["action"])
        assert env.action_spec.is_in(a)
        actions.append(a)
    assert not torch.equal(actions[0], actions[1])  # three different networks
    # the batched policy: seed k's actor on group k
    batched = results[0].batched_policy
    assert all(r.batched_policy is batched for r in results)
    many = TensorDict(observation=obs.repeat(3, 1), batch_size=[3 * obs.shape[0]])
    with torch.no_grad():
        out = batched(many)["action"].reshape(3, obs.shape[0], -1)
    for k in range(3):
        torch.testing.assert_close(out[k], actions[k], rtol=1e-5, atol=1e-6)


def test_seed_set_curves_per_seed(seed_set):
    cfg, _, results = seed_set
    names = {"train/episode_return", "train/mse", "train/loss_objective", "train/lr"}
    for res in results:
        assert names <= set(res.curves)
        steps = [s for s, _ in res.curves["train/episode_return"]]
        assert steps == [1200, 2400, 3600, 4800]
    returns = [tuple(x for _, x in r.curves["train/episode_return"]) for r in results]
    assert len(set(returns)) == 3  # each seed its own episodes
    assert results[0].curves["train/lr"] == results[1].curves["train/lr"]


@pytest.mark.parametrize("algo", ["ppo", pytest.param("ddpg", marks=pytest.mark.slow)])
def test_seed_set_resumes_bit_identical(tmp_path, monkeypatch, algo):
    torch.set_num_threads(1)
    cfg = _cfg(algo, "train.total_frames=2400")  # PPO: 2 batches, DDPG: 12 (6 after warm-up)
    full = train_seeds(cfg, [0, 1], [tmp_path / "a0", tmp_path / "a1"])

    class Killed(Exception):
        pass

    count = [0]

    def save(obj, path, **kw):
        atomic_save(obj, path, **kw)
        count[0] += 1
        if count[0] == 1:
            raise Killed

    monkeypatch.setattr(loop, "atomic_save", save)
    dirs = [tmp_path / "b0", tmp_path / "b1"]
    with pytest.raises(Killed):
        train_seeds(cfg, [0, 1], dirs)
    resumed = train_seeds(dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, resume=True)), [0, 1], dirs)  # fmt: skip
    for a, b in zip(full, resumed):
        x, y = _actor(a.policy), _actor(b.policy)
        assert all(torch.equal(x[k], y[k]) for k in x)
        assert _curves(a) == _curves(b)
        assert all(torch.equal(a.norm_state[k], b.norm_state[k]) for k in a.norm_state)


def test_train_seeds_bad_input(tmp_path):
    cfg = _cfg("ppo")
    with pytest.raises(ValueError, match="distinct"):
        train_seeds(cfg, [1, 1], [tmp_path / "a", tmp_path / "b"])
    with pytest.raises(ValueError, match="job_dirs"):
        train_seeds(cfg, [0, 1], [tmp_path / "a"])
    with pytest.raises(ValueError, match="algo='none'"):
        train_seeds(load(["algo=none"]), [0], [tmp_path / "a"])
