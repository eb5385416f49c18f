"""A seed set as a batch dimension: each group of a grouped env is its seed's single-seed env.

``make_env(cfg, E, seeds=[...])`` / ``make_train_env(cfg, seeds=[...])`` build one env of
``len(seeds) * E`` episodes; group ``k`` (episodes ``k * E .. (k + 1) * E - 1``) must give, bit
for bit, what the single-seed env of seed ``seeds[k]`` gives for the same actions: every key
of every step (observations, rewards, done flags, the plant, channel, attack and controller
outputs) over whole episodes and across the resets, and the same state.
"""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from cps_bench.agents.training import make_train_env
from cps_bench.config.scenarios import scenario_config
from cps_bench.config.schema import load
from cps_bench.controllers.assembly import make_env
from cps_bench.controllers.base import GroupedRunningNorm, RunningNorm, controller_of
from cps_bench.envs.draws import Draws, GroupedDraws

STEPS = 40  # episode length of the cheap configs; the runs below cross two resets
SEEDS = [0, 3, 11]
PER = 4


def cheap(*overrides: str) -> object:
    return load(
        [f"episode.steps={STEPS}", f"train.num_envs={PER}", "algo=ppo", *overrides],
    )


def assert_same(grouped, singles, where: str) -> None:
    """Every key of the grouped tensordict is the concatenation of the singles' (exactly)."""
    keys = sorted(grouped.keys(True, True), key=str)
    assert keys == sorted(singles[0].keys(True, True), key=str), where
    for key in keys:
        got = grouped.get(key)
        want = torch.cat([td.get(key) for td in singles])
        assert got.dtype == want.dtype, (where, key)
        assert torch.equal(got, want), f"{where}: {key} differs"


def run_side_by_side(grouped_env, single_envs, steps: int, *, seed: int = 0) -> None:
    """Step both with the same per-group random actions (within the action bounds)."""
    gen = torch.Generator().manual_seed(seed)
    td_g = grouped_env.reset()
    td_s = [env.reset() for env in single_envs]
    assert_same(td_g, td_s, "reset")
    spec = grouped_env.action_spec
    high = spec.space.high
    per = td_s[0].batch_size[0]
    for k in range(steps):
        a = (2 * torch.rand(spec.shape, generator=gen) - 1) * high
        td_g.set("action", a.to(spec.dtype))
        for i, td in enumerate(td_s):
            td.set("action", a[i * per : (i + 1) * per].to(spec.dtype).clone())
        out_g, td_g = grouped_env.step_and_maybe_reset(td_g)
        pairs = [env.step_and_maybe_reset(td) for env, td in zip(single_envs, td_s)]
        assert_same(out_g, [p[0] for p in pairs], f"step {k}")
        td_s = [p[1] for p in pairs]
        assert_same(td_g, td_s, f"after step {k}")


def singles_of(cfg, seeds):
    return [make_train_env(replace(cfg, seed=s)) for s in seeds]


# -- the draws ---------------------------------------------------------------------------------
def test_grouped_draws_give_each_group_its_seeds_numbers():
    g = GroupedDraws(SEEDS, PER)
    singles = [Draws(s) for s in SEEDS]
    B = len(SEEDS) * PER
    calls = [
        ("uniform", ("channel.drop", (B,))),
        ("normal", ("channel.noise", (B,))),
        ("integers", ("channel.delay", 4, (B,))),
        ("uniform", ("plant.xi", (B, 2))),
        ("normal", ("attack.noise.n", (B,))),
    ]
    for method, args in calls:
        got = getattr(g, method)(*args)
        sub = (*args[:-1], (PER, *args[-1][1:]))
        want = torch.cat([getattr(d, method)(*sub) for d in singles])
        assert got.shape == args[-1] and torch.equal(got, want), method
    # the state: each group's streams, restored exactly
    state = g.get_state()
    assert len(state) == len(SEEDS)
    one = singles[1].get_state()
    assert state[1].keys() == one.keys() and all(torch.equal(state[1][n], one[n]) for n in one)
    a = g.normal("x.y", (B,))
    g.set_state(state)
    assert torch.equal(g.normal("x.y", (B,)), a)


def test_grouped_draws_refuse_what_is_not_the_whole_batch():
    g = GroupedDraws([0, 1], 4)
    for shape in [(4,), (), (2, 8)]:
        with pytest.raises(ValueError, match="shape\\[0\\] must be 8"):
            g.uniform("channel.drop", shape)
    with pytest.raises(ValueError, match="one seed per group"):
        g.seed(3)
    with pytest.raises(ValueError, match="stream states \\(one per group\\)"):
        g.set_state(Draws(0).get_state())
    with pytest.raises(ValueError, match="per=0"):
        GroupedDraws([0], 0)
    g.seed([5, 6])
    assert torch.equal(g.uniform("u.v", (8,))[4:], Draws(6).uniform("u.v", (4,)))


# -- whole environments ------------------------------------------------------------------------
@pytest.mark.parametrize(
    "overrides",
    [
        ["controller=pid"],  # lpv, lossy channel, the training mix, random timing and magnitudes
        ["controller=mpc", "algo=ddpg"],
        pytest.param(["controller=pid", "plant=second_order"], marks=pytest.mark.slow),
        pytest.param(["controller=mpc", "plant=tank", "algo=ddpg"], marks=pytest.mark.slow),
        ["controller=pid", "controller.obs=extended", "attack.target=actuator"],
        pytest.param(
            ["controller=mpc", "plant=second_order", "algo=ddpg"], marks=pytest.mark.slow
        ),  # Kalman filter
    ],
    ids=lambda o: "-".join(x.split("=")[-1] for x in o),
)
def test_training_env_groups_are_the_single_seed_envs(overrides):
    cfg = cheap(*overrides)
    grouped = make_train_env(cfg, seeds=SEEDS)
    assert grouped.batch_size == torch.Size([len(SEEDS) * PER])
    singles = singles_of(cfg, SEEDS)
    run_side_by_side(grouped, singles, 2 * STEPS + 5)
    # the normaliser of group k holds exactly seed k's statistics, in its format
    norm = controller_of(grouped).norm
    for k, env in enumerate(singles):
        want = controller_of(env).norm.state_dict()
        got = norm.group_state(k)
        assert list(got) == list(want)
        for name in want:
            assert got[name].shape == want[name].shape
            assert torch.equal(got[name], want[name]), name


@pytest.mark.parametrize(
    "controller",
    ["pid", "mpc", *(pytest.param(c, marks=pytest.mark.slow) for c in ("adaptive", "koopman"))],
)
def test_evaluation_scenario_env_groups_are_the_single_seed_envs(controller):
    extra = (
        ["controller.id_steps=200", "controller.id_episodes=4"] if controller == "koopman" else []
    )
    cfg = cheap(f"controller={controller}", "algo=none", *extra)
    run = [2, 5]
    cfg_sc = scenario_config(cfg, "noise")
    off = cfg.eval.seed_offset
    seeds = [s + off for s in run]
    attacks = [cfg_sc.attack.name]
    grouped = make_env(cfg_sc, 4, attacks=attacks, seeds=seeds, run_seeds=run)
    singles = [
        make_env(replace(cfg_sc, seed=r), 4, attacks=attacks, seed=s) for r, s in zip(run, seeds)
    ]
    for env in (grouped, *singles):
        controller_of(env).freeze_norm(True)
    run_side_by_side(grouped, singles, STEPS + 3, seed=1)


def test_koopman_groups_use_their_own_identified_models():
    cfg = cheap(
        "controller=koopman", "algo=none", "controller.id_steps=200", "controller.id_episodes=4"
    )
    env = make_env(cfg, 2, seeds=[0, 1, 0])
    models = [m for m, _ in controller_of(env).group_models]
    assert models[0] is models[2]
    assert not torch.equal(torch.as_tensor(models[0].A), torch.as_tensor(models[1].A))


def test_grouped_env_state_dict_round_trip():
    cfg = cheap("controller=mpc", "algo=ddpg")
    a, b = make_train_env(cfg, seeds=SEEDS), make_train_env(cfg, seeds=SEEDS)
    gen = torch.Generator().manual_seed(3)
    td = a.reset()
    b.reset()
    for _ in range(STEPS // 2 + 7):  # mid-episode
        td.set("action", torch.rand(a.action_spec.shape, generator=gen) * 0.1)
        _, td = a.step_and_maybe_reset(td)
    state = a.state_dict()
    assert len(state["base_env._extra_state"]["draws"]) == len(SEEDS)
    b.load_state_dict(state)
    td_b = td.clone()
    for k in range(STEPS):  # across the next reset
        act = torch.rand(a.action_spec.shape, generator=gen) * 0.1
        td.set("action", act)
        td_b.set("action", act.clone())
        out_a, td = a.step_and_maybe_reset(td)
        out_b, td_b = b.step_and_maybe_reset(td_b)
        assert_same(out_a, [out_b], f"step {k}")
    norm_a, norm_b = controller_of(a).norm, controller_of(b).norm
    assert isinstance(norm_b, GroupedRunningNorm)
    assert norm_b._ns == norm_a._ns and torch.equal(norm_a.sum, norm_b.sum)


def test_seed_sets_refuse_a_detector_and_a_second_seed():
    cfg = cheap("detector=cusum", "detector.threshold=6", "detector.sigma=0.05")
    with pytest.raises(ValueError, match="detector=cusum is not allowed with a seed set"):
        make_env(cfg, 2, seeds=[0, 1])
    with pytest.raises(ValueError, match="give one of them"):
        make_env(cheap(), 2, seed=1, seeds=[0, 1])
    with pytest.raises(ValueError, match="as long as seeds"):
        make_env(cheap(), 2, seeds=[0, 1], run_seeds=[0])


# -- the normaliser ----------------------------------------------------------------------------
def test_grouped_norm_is_each_groups_running_norm_with_masks_and_freezing():
    dim, G, per = 5, 3, 4
    gen = torch.Generator().manual_seed(0)
    grouped = GroupedRunningNorm(dim, groups=G, per=per, clip=3.0)
    singles = [RunningNorm(dim, clip=3.0) for _ in range(G)]
    masks = [None, torch.rand(G * per, generator=gen) < 0.5, None]
    mask_g1_empty = torch.ones(G * per, dtype=torch.bool)
    mask_g1_empty[per : 2 * per] = False  # group 1 gets no column: it keeps passing x through
    for i, mask in enumerate([mask_g1_empty, *masks, *masks]):
        x = torch.randn(dim, G * per, generator=gen) * (i + 1) + i
        got = grouped(x, mask)
        want = torch.cat(
            [
                s(
                    x[:, k * per : (k + 1) * per],
                    None if mask is None else mask[k * per : (k + 1) * per],
                )
                for k, s in enumerate(singles)
            ],
            dim=1,
        )
        assert torch.equal(got, want), i
    for k, s in enumerate(singles):
        assert all(torch.equal(grouped.group_state(k)[n], v) for n, v in s.state_dict().items())
        assert torch.equal(grouped.mean[k], s.mean) and torch.equal(grouped.std[k], s.std)
    # frozen: no update
    grouped.frozen = True
    before = grouped.sum.clone()
    grouped(torch.randn(dim, G * per, generator=gen))
    assert torch.equal(grouped.sum, before)
    # one group's state in and out, in the single-seed format; a copy as a RunningNorm
    fresh = GroupedRunningNorm(dim, groups=G, per=per, clip=3.0)
    for k, s in enumerate(singles):
        fresh.load_group_state(k, s.state_dict())
    x = torch.randn(dim, 2 * G * per, generator=gen)  # two batches of columns (T = 2)
    halves = [x[:, : G * per], x[:, G * per :]]
    want = torch.cat([grouped.normalise(h) for h in halves], dim=1)
    assert torch.equal(fresh.normalise(x), want)
    for k in range(G):  # one group's rows, any number, with its own statistics
        rows = x[:, :7]
        assert torch.equal(grouped.normalise_group(k, rows), grouped.group(k).normalise(rows))
    one = grouped.group(1)
    assert isinstance(one, RunningNorm) and one.frozen
    assert torch.equal(one.normalise(halves[0][:, per : 2 * per]), want[:, per : 2 * per])
    with pytest.raises(ValueError, match="norm_state of group 0"):
        fresh.load_group_state(0, {"count": torch.tensor(1.0)})
    with pytest.raises(ValueError, match="not a multiple"):
        fresh.normalise(torch.zeros(dim, 5))


def test_grouped_env_loads_each_seeds_norm_state_like_evaluation():
    """What evaluation does: each group gets its seed's saved ``norm_state``, frozen."""
    cfg = cheap("controller=pid", "algo=none")
    trained = singles_of(cfg, SEEDS)
    for env in trained:  # statistics from one episode of each seed
        td = env.reset()
        for _ in range(STEPS):
            td.set("action", torch.zeros(env.action_spec.shape))
            _, td = env.step_and_maybe_reset(td)
    states = [controller_of(e).norm.state_dict() for e in trained]
    grouped = make_env(cfg, 2, seeds=[s + 1 for s in SEEDS], run_seeds=SEEDS)
    w = controller_of(grouped)
    for k, st in enumerate(states):
        w.norm.load_group_state(k, st)
    w.freeze_norm(True)
    singles = []
    for s, st in zip(SEEDS, states):
        e = make_env(replace(cfg, seed=s), 2, seed=s + 1)
        controller_of(e).norm.load_state_dict(st)
        controller_of(e).freeze_norm(True)
        singles.append(e)
    run_side_by_side(grouped, singles, STEPS + 2, seed=4)


def test_mpc_groups_of_one_episode_solve_as_a_batch_of_one():
    """At one episode per seed each group takes the single-instance path, as its env would."""
    cfg = cheap("controller=mpc", "algo=none")
    grouped = make_env(cfg, 1, seeds=[4, 9])
    singles = [make_env(replace(cfg, seed=s), 1, seed=s) for s in (4, 9)]
    run_side_by_side(grouped, singles, STEPS + 2, seed=2)
