"""evaluate_seeds: the evaluation of a seed set in one env per scenario equals each seed's evaluate.

For a baseline (no policy) and for per-seed policies through :class:`GroupedPolicy`, result
``k`` must be ``evaluate(cfg with seed=seeds[k], ...)`` bit for bit: every KPI of every row
but the measured timing ones, every recorded trajectory, the attack windows, the fallbacks.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from cps_bench.agents.training import make_train_env
from cps_bench.config.schema import load
from cps_bench.controllers.base import controller_of
from cps_bench.evaluation.evaluate import GroupedPolicy, evaluate, evaluate_seeds

TIMING = {"step_time_max_ms", "step_time_mean_ms", "step_time_p99_ms"}
SEEDS = [0, 2, 7]
CHEAP = [
    "episode.steps=100",
    "kpi.post_delay=0.5",
    "eval.episodes=3",
    "eval.scenarios=[noise,fdi,drift]",
    # side by side in one env: noise, fdi, drift, replay, fdi_long, drift_fast (sensor); in
    # another dos_act, noise_act, fdi_act (actuator); noise draws for its own groups only
    "eval.heldout=[replay,fdi_long,dos_act,noise_act,drift_fast,fdi_act]",
    "eval.timing_steps=5",
]


def cheap(*overrides: str):
    return load([*CHEAP, *overrides])


def assert_same_result(got, want) -> None:
    assert [r.scenario for r in got.scenarios] == [r.scenario for r in want.scenarios]
    assert got.window == want.window and got.Ts == want.Ts
    for a, b in zip(got.scenarios, want.scenarios):
        assert a.param_names == b.param_names and a.fallbacks == b.fallbacks, a.scenario
        assert sorted(a.arrays) == sorted(b.arrays)
        for name in b.arrays:
            x, y = a.arrays[name], b.arrays[name]
            assert x.shape == y.shape and x.dtype == y.dtype, (a.scenario, name)
            assert np.array_equal(x, y, equal_nan=True), (a.scenario, name)
        assert a.kpis.keys() == b.kpis.keys()
    assert len(got.rows) == len(want.rows)
    for r, w in zip(got.rows, want.rows):
        assert r.keys() == w.keys()
        for key in w:
            if key in TIMING:
                continue
            same = r[key] == w[key] or (
                isinstance(w[key], float) and math.isnan(w[key]) and math.isnan(r[key])
            )
            assert same, (w["scenario"], key, r[key], w[key])


KOOPMAN = ["controller=koopman", "controller.id_steps=200", "controller.id_episodes=4"]


@pytest.mark.parametrize(
    "overrides",
    [
        ["controller=pid"],
        pytest.param(["controller=pid", "controller.tuning=simc"], marks=pytest.mark.slow),
        pytest.param(["controller=mpc"], marks=pytest.mark.slow),
        pytest.param(["controller=mpc", "controller.oracle=true"], marks=pytest.mark.slow),
        pytest.param(["controller=adaptive"], marks=pytest.mark.slow),
        pytest.param(KOOPMAN, marks=pytest.mark.slow),
    ],
    ids=["pid", "pid_simc", "mpc", "mpc_oracle", "adaptive", "koopman"],
)
def test_baselines_equal_each_seeds_evaluate(overrides):
    cfg = cheap(*overrides, "algo=none")
    got = evaluate_seeds(cfg, SEEDS, train_time_s=[1.0, 2.0, 3.0], cpu_pct=50.0)
    assert len(got) == len(SEEDS)
    for k, s in enumerate(SEEDS):
        want = evaluate(replace(cfg, seed=s), train_time_s=[1.0, 2.0, 3.0][k], cpu_pct=50.0)
        assert_same_result(got[k], want)
    # the seeds differ (otherwise the comparison above would not see a mixed-up group)
    assert not np.array_equal(got[0].scenarios[0].arrays["y"], got[1].scenarios[0].arrays["y"])


def random_actor(obs_dim: int, act_dim: int, high: torch.Tensor, seed: int) -> TensorDictModule:
    torch.manual_seed(seed)
    net = nn.Sequential(nn.Linear(obs_dim, 16), nn.Tanh(), nn.Linear(16, act_dim), nn.Tanh())

    class Scaled(nn.Module):
        def forward(self, obs):
            return net(obs) * high

    return TensorDictModule(Scaled(), in_keys=["observation"], out_keys=["action"])


def norm_state_of(cfg, seed: int) -> dict:
    """Observation statistics of some training steps of the seed (a trained run's norm_state)."""
    env = make_train_env(replace(cfg, seed=seed))
    td = env.reset()
    for _ in range(25):
        td.set("action", torch.zeros(env.action_spec.shape))
        _, td = env.step_and_maybe_reset(td)
    return controller_of(env).norm.state_dict()


@pytest.mark.parametrize("controller", ["pid", pytest.param("mpc", marks=pytest.mark.slow)])
def test_grouped_policies_equal_each_seeds_evaluate(controller):
    cfg = cheap(f"controller={controller}", "algo=ppo", "train.num_envs=2")
    seeds = SEEDS[:2]
    probe = make_train_env(cfg)
    w = controller_of(probe)
    high = w.action_high
    policies = [random_actor(w.obs_dim, w.action_dim, high, 10 + k) for k in range(2)]
    norms = [norm_state_of(cfg, s) for s in seeds]
    calls = []

    def counting(td):
        calls.append(td.batch_size[0])
        return GroupedPolicy(policies, cfg.eval.episodes)(td)

    got = evaluate_seeds(cfg, seeds, policies=policies, norm_states=norms)
    batched = evaluate_seeds(
        cfg, seeds, policies=policies, norm_states=norms, batched_policy=counting
    )
    n_sc = len(cfg.eval.scenarios) + len(cfg.eval.heldout)
    assert calls == [len(seeds) * cfg.eval.episodes] * (n_sc * cfg.episode.steps)
    for k, s in enumerate(seeds):
        want = evaluate(replace(cfg, seed=s), policy=policies[k], norm_state=norms[k])
        assert_same_result(got[k], want)
        assert_same_result(batched[k], want)
    # the policies act: their parameters move away from the fixed start
    assert np.ptp(got[0].scenarios[0].arrays["params"]) > 0


def test_grouped_policy_splits_by_group_and_checks_the_batch():
    seen = []

    def make(c):
        def policy(td):
            seen.append(td.get("observation").clone())
            td.set("action", torch.full((td.batch_size[0], 1), float(c)))
            return td

        return policy

    gp = GroupedPolicy([make(1), make(2)], 3)
    obs = torch.arange(12.0).reshape(6, 2)
    out = gp(TensorDict({"observation": obs}, batch_size=[6]))
    assert torch.equal(out["action"][:, 0], torch.tensor([1.0, 1, 1, 2, 2, 2]))
    assert torch.equal(seen[0], obs[:3]) and torch.equal(seen[1], obs[3:])
    with pytest.raises(ValueError, match="expected 6"):
        gp(TensorDict({"observation": obs[:4]}, batch_size=[4]))


def test_grouped_policy_applies_plain_modules_on_tensors_as_their_tensordict_call():
    nets = [random_actor(3, 1, torch.tensor([0.5]), 20 + k) for k in range(2)]
    hooked = random_actor(3, 1, torch.tensor([0.5]), 22)
    seen = []
    hooked.register_forward_hook(lambda mod, args, out: seen.append(1))
    gp = GroupedPolicy([*nets, hooked], 4)
    assert [fn is not None for fn in gp._tensor_fns] == [True, True, False]
    obs = torch.randn(12, 3)
    with torch.no_grad():
        got = gp(TensorDict({"observation": obs}, batch_size=[12]))["action"]
        want = torch.cat(
            [p(TensorDict({"observation": obs[4 * k : 4 * k + 4]}, [4]))["action"]
             for k, p in enumerate([*nets, hooked])]
        )  # fmt: skip
    assert torch.equal(got, want)
    assert len(seen) == 2  # the hooked policy went through its TensorDict call both times


def test_progress_per_seed_and_refusals():
    cfg = cheap("controller=pid", "algo=none", "eval.heldout=[]", "eval.scenarios=[fdi]")
    logs = {0: [], 1: []}
    shared = []
    evaluate_seeds(cfg, [0, 1], progress=[logs[0].append, logs[1].append])
    evaluate_seeds(cfg, [0, 1], progress=shared.append)
    single = []
    evaluate(cfg, progress=single.append)
    strip = [m.split("(")[0] for m in single]
    assert [m.split("(")[0] for m in logs[0]] == strip
    assert (
        len(logs[1]) == 1 and shared[0].startswith("[seed 0]") and shared[1].startswith("[seed 1]")
    )
    # the scenarios run grouped in 2 envs, the lines still come in the suite's order
    suite = cheap("controller=pid", "algo=none")
    lines, single = [], []
    evaluate_seeds(suite, [0], progress=lines.append)
    evaluate(suite, progress=single.append)
    assert [m.split()[2] for m in lines] == [m.split()[0] for m in single]  # "[seed 0] <name>"
    assert [m.split()[0] for m in single] == [*suite.eval.scenarios, *suite.eval.heldout]
    with pytest.raises(ValueError, match="detector=cusum is not allowed in evaluate_seeds"):
        evaluate_seeds(
            cheap("detector=cusum", "detector.threshold=6", "detector.sigma=0.05"), [0, 1]
        )
    with pytest.raises(ValueError, match="batched_policy needs policies"):
        evaluate_seeds(cfg, [0, 1], batched_policy=lambda td: td)
    with pytest.raises(ValueError, match="train_time_s has 3 entries, needs 2"):
        evaluate_seeds(cfg, [0, 1], train_time_s=[1.0, 2.0, 3.0])
