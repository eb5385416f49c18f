from __future__ import annotations

import itertools

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from cps_bench.config.registry import ATTACKS
from cps_bench.config.schema import load
from cps_bench.controllers.assembly import make_env
from cps_bench.envs.attacks import types_for
from tests.oracle import ORACLE_TYPES, ScriptedDraws, make_streams, oracle_episode

T = 120  # steps simulated in the oracle comparisons


def _rollout_inputs(env, u_seq: torch.Tensor):
    """Step ``env`` (no controller) with plant inputs ``u_seq`` [T, B]; stack outputs."""
    td = env.reset()
    rows = [td.clone()]
    for t in range(u_seq.shape[0]):
        td.set("action", u_seq[t].unsqueeze(-1).to(env.action_spec.dtype))
        td = env.step(td)
        rows.append(td["next"].clone())
        td = td["next"]
    return rows


@pytest.mark.parametrize("channel", ["lossy", "ideal"])
@pytest.mark.parametrize("attack", ATTACKS)
@pytest.mark.parametrize("target", ["sensor", "actuator"])
def test_check_env_specs(channel, attack, target):
    if attack not in types_for(target):
        pytest.skip(f"attack={attack} does not act on the {target}")
    cfg = load([f"channel={channel}", f"attack={attack}", f"attack.target={target}"])
    check_env_specs(make_env(cfg, 3, controller=False, reward=False))


@pytest.mark.parametrize("controller", ["pid"])
def test_check_env_specs_full_env(controller):
    check_env_specs(
        make_env(load([f"controller={controller}"]), 5, attacks=list(types_for("sensor")))
    )


FIXED = "attack.timing=fixed"
NO_HELDOUT = "eval.heldout=[]"  # windows too early for the held-out replay
# random timing within the oracle's T = 120 steps: k_a in [48, 60], k_b - k_a in [30, 45]
EARLY = [
    NO_HELDOUT,
    "attack.onset_min=0.16",
    "attack.onset_max=0.2",
    "attack.duration_min=0.1",
    "attack.duration_max=0.15",
]
CASES = [
    # (overrides, batch size, attack types)
    ([FIXED, NO_HELDOUT, "channel=lossy", "attack.start=0.2", "attack.end=0.3"], 1, ["dos"]),
    ([FIXED, NO_HELDOUT, "channel=lossy", "attack.start=0.2", "attack.end=0.35"], 7, ORACLE_TYPES),
    (["channel=lossy", "channel.p_drop=0.4", "channel.max_delay=4"], 5, ["none"]),
    (
        [FIXED, NO_HELDOUT, "channel=ideal", "attack.start=0.1", "attack.end=0.3"],
        4,
        ["drift", "fdi", "noise"],
    ),
    (
        [
            FIXED,
            NO_HELDOUT,
            "channel=lossy",
            "attack.target=actuator",
            "attack.start=0.1",
            "attack.end=0.3",
        ],
        6,
        ORACLE_TYPES,
    ),
    (
        ["plant.tau_schedule=sinusoid", "plant.tau_period=3.0", "channel.drift_start=0.05"],
        3,
        ["noise"],
    ),
    (
        [
            FIXED,
            NO_HELDOUT,
            "channel=lossy",
            "channel.max_delay=0",
            "attack.start=0.0",
            "attack.end=0.2",
        ],
        2,
        ["dos"],
    ),
    # every episode its own window and (training) its own magnitudes, replay included
    ([*EARLY, "channel=lossy", "attack.magnitudes=random"], 9, ORACLE_TYPES),
    (
        [*EARLY, "channel=ideal", "attack.target=actuator", "attack.magnitudes=random"],
        8,
        ORACLE_TYPES,
    ),
    ([*EARLY, "channel=lossy"], 6, ["replay"]),
    # many load steps (2 per second) with the paper's reference; no load, a constant setpoint
    (["disturbance=step", "disturbance.step.rate=2.0", "episode.reference=paper"], 4, ["none"]),
    (["disturbance=walk", "disturbance.walk.tau=0.5", "episode.ref_changes=0"], 3, ["fdi"]),
    (["disturbance=none", "plant.r_range=[1.0,4.0]"], 3, ["drift"]),
    ([*EARLY, "channel=lossy", "attack.target=actuator"], 5, ["replay", "fdi"]),
]


@pytest.mark.parametrize("overrides,B,types", CASES)
def test_matches_scalar_oracle(overrides, B, types):
    cfg = load([*overrides, "episode.steps=300"])
    streams = make_streams(
        T + 2,
        B,
        max_delay=cfg.channel.max_delay,
        n_types=len(types),
        seed=B,
        ref_changes=cfg.episode.ref_changes,
    )
    env = make_env(
        cfg,
        B,
        attacks=types,
        controller=False,
        reward=False,
        dtype=torch.float64,
        draws=ScriptedDraws(streams),
    )
    g = torch.Generator().manual_seed(1)
    u_seq = torch.rand(T, B, generator=g, dtype=torch.float64) * 14.0 - 2.0  # also outside bounds
    rows = _rollout_inputs(env, u_seq)
    for b in range(B):
        ref = oracle_episode(cfg, streams, b, u_seq[:, b].tolist(), types)
        f64 = torch.float64
        y = torch.tensor([float(r["plant", "y"][b]) for r in rows], dtype=f64)
        ym = torch.tensor([float(r["y_meas"][b]) for r in rows], dtype=f64)
        act = [bool(r["attack", "active"][b]) for r in rows]
        u = torch.tensor([float(r["plant", "u"][b]) for r in rows[1:]], dtype=f64)
        d = torch.tensor([float(r["plant", "d"][b]) for r in rows[1:]], dtype=f64)
        r_ = torch.tensor([float(r["ref", "r"][b]) for r in rows], dtype=f64)
        tau = torch.tensor([float(r["plant", "tau"][b]) for r in rows[:-1]], dtype=f64)
        torch.testing.assert_close(
            y, torch.tensor(ref["y"], dtype=torch.float64), rtol=0, atol=1e-12
        )
        torch.testing.assert_close(
            ym, torch.tensor(ref["y_meas"], dtype=torch.float64), rtol=0, atol=1e-12
        )
        torch.testing.assert_close(
            u, torch.tensor(ref["u"], dtype=torch.float64), rtol=0, atol=1e-12
        )
        torch.testing.assert_close(
            tau, torch.tensor(ref["tau"], dtype=torch.float64), rtol=0, atol=1e-12
        )
        torch.testing.assert_close(d, torch.tensor(ref["d"], dtype=f64), rtol=0, atol=1e-12)
        torch.testing.assert_close(
            r_, torch.tensor(ref["r"][: len(rows)], dtype=f64), rtol=0, atol=1e-12
        )
        assert act == ref["active"]


def _const_rollout(overrides, *, steps=300, u=2.0, B=2, attacks=None, seed=0):
    cfg = load(["attack.timing=fixed", *overrides])  # the 50-70 % window: k = 150..209
    env = make_env(cfg, B, attacks=attacks, controller=False, reward=False, seed=seed)
    keys = ("plant", "y_meas", "attack")
    td = env.reset()
    out = [td.select(*keys).clone()]
    for _ in range(steps - 1):
        td.set("action", torch.full((B, 1), u))
        td = env.step(td)["next"]
        out.append(td.select(*keys).clone())
    return cfg, torch.stack(out, dim=1)  # [B, steps]


def test_dos_holds_value_across_window():
    cfg, td = _const_rollout(["attack=dos", "channel=lossy"])
    k_a, k_b = 150, 210
    ym = td["y_meas"]
    assert torch.all(ym[:, k_a:k_b] == ym[:, k_a : k_a + 1])
    assert not torch.all(ym[:, k_b : k_b + 10] == ym[:, k_a : k_a + 1])
    assert td["attack", "active"][:, k_a:k_b].all() and not td["attack", "active"][:, :k_a].any()


def test_drift_attack_grows_at_rate():
    _, clean = _const_rollout(["attack=none", "channel=ideal"])
    cfg, td = _const_rollout(["attack=drift", "channel=ideal", "attack.rate=0.3"])
    diff = td["y_meas"] - clean["y_meas"]
    k = torch.arange(300)
    expected = torch.where((k >= 150) & (k < 210), 0.3 * (k - 150) * 0.1, torch.zeros(()))
    torch.testing.assert_close(diff, expected.expand_as(diff).to(diff.dtype), atol=1e-5, rtol=0)


def test_fdi_shift_equals_bias():
    _, clean = _const_rollout(["attack=none", "channel=ideal"])
    _, td = _const_rollout(["attack=fdi", "channel=ideal", "attack.bias=0.7"])
    diff = td["y_meas"] - clean["y_meas"]
    torch.testing.assert_close(diff[:, 150:210], torch.full((2, 60), 0.7), atol=1e-5, rtol=0)
    assert diff[:, :150].abs().max() == 0 and diff[:, 210:].abs().max() == 0


def test_noise_attack_std():
    _, clean = _const_rollout(["attack=none", "channel=ideal"], B=64)
    _, td = _const_rollout(["attack=noise", "channel=ideal", "attack.gain=20"], B=64)
    diff = (td["y_meas"] - clean["y_meas"])[:, 150:210]
    assert abs(diff.std().item() - 20 * 0.01) < 0.02
    assert (td["y_meas"] - clean["y_meas"])[:, :150].abs().max() == 0


def test_actuator_fdi_shifts_input():
    _, td = _const_rollout(["attack=fdi", "attack.target=actuator", "channel=ideal"], u=2.0)
    u = td["plant", "u"][:, 1:]  # u of the step that led to row k+1, i.e. u_k
    assert torch.allclose(u[:, 150:210], torch.tensor(2.5)) and torch.allclose(
        u[:, :150], torch.tensor(2.0)
    )


def test_dropout_holds_last_value():
    _, td = _const_rollout(["channel=lossy", "channel.p_drop=1.0"], u=3.0)
    # every packet lost: the receiver keeps the initial output (drift still adds on top)
    ym = td["y_meas"][:, :90]
    assert torch.all(ym == 0.0)
    assert td["plant", "y"][:, 89].min() > 1.0


def test_dropout_partial_holds_previous_sample():
    cfg, td = _const_rollout(
        ["channel=lossy", "channel.p_drop=0.5", "channel.max_delay=0", "channel.drift_rate=0.0"],
        u=3.0,
        B=8,
    )
    ym = td["y_meas"]
    same = ym[:, 1:] == ym[:, :-1]
    # about half of the steps hold (dropped); the held value is the previous one exactly
    frac = same.float().mean().item()
    assert 0.35 < frac < 0.65


def test_delay_never_goes_back_in_time():
    # with a rising true output and no noise, a measurement that went back in time would decrease
    _, td = _const_rollout(
        [
            "channel=lossy",
            "channel.noise_std=0.0",
            "channel.max_delay=5",
            "channel.p_drop=0.2",
            "channel.drift_rate=0.0",
        ],
        u=10.0,
        B=16,
        steps=60,
    )
    ym = td["y_meas"]
    assert torch.all(ym[:, 1:] >= ym[:, :-1])
    assert torch.any(ym[:, 1:] == ym[:, :-1])  # delays/drops cause holds
    assert torch.all(ym <= td["plant", "y"] + 1e-6)  # never ahead of the truth


def test_channel_drift_starts_at_drift_start():
    _, clean = _const_rollout(["channel=ideal"])
    _, td = _const_rollout(
        [
            "channel=lossy",
            "channel.noise_std=0.0",
            "channel.p_drop=0.0",
            "channel.max_delay=0",
            "channel.drift_start=0.4",
            "channel.drift_rate=0.001",
        ]
    )
    bias = (td["y_meas"] - clean["y_meas"])[0]
    assert bias[:121].abs().max() < 1e-6
    torch.testing.assert_close(
        bias[121:125], torch.tensor([1e-3, 2e-3, 3e-3, 4e-3]), atol=1e-5, rtol=0
    )


def test_training_mix_draws_attack_per_episode():
    cfg = load([])
    types = types_for("sensor")
    env = make_env(cfg, 256, attacks=list(types), controller=False, reward=False)
    ids = env.reset()["attack", "id"]
    counts = torch.bincount(ids, minlength=len(ATTACKS.names()))
    # every type of the mix present, roughly uniform (256 / 7 = 37 each)
    assert (counts[[ATTACKS.index(t) for t in types]] > 20).all()


def test_partial_reset_only_masked():
    cfg = load([])
    env = make_env(cfg, 4, controller=False, reward=False)
    td = env.reset()
    for _ in range(20):
        td.set("action", torch.full((4, 1), 5.0))
        td = env.step(td)["next"]
    y_before = td["plant", "y"].clone()
    k_before = td["plant", "k"].clone()
    mask = torch.tensor([True, False, True, False]).unsqueeze(-1)
    td.set("_reset", mask)
    out = env.reset(td)
    assert torch.all(out["plant", "k"] == torch.tensor([0, 20, 0, 20]))
    assert torch.all(out["plant", "y"][[0, 2]] == 0.0)
    assert torch.all(out["plant", "y"][[1, 3]] == y_before[[1, 3]])
    assert torch.all(k_before == 20)
    # the plant's own state follows: un-reset episodes keep evolving from where they were
    out.set("action", torch.full((4, 1), 5.0))
    nxt = env.step(out)["next"]
    assert torch.all(nxt["plant", "k"] == torch.tensor([1, 21, 1, 21]))


def _random_rollout(seed, B=4, steps=50):
    cfg = load(["channel=lossy", "attack=noise", "attack.start=0.0", "attack.end=0.5"])
    env = make_env(cfg, B, seed=seed, attacks=list(types_for("sensor")), controller=False,
                   reward=False)  # fmt: skip
    g = torch.Generator().manual_seed(123)
    td = env.reset()
    ys = []
    for _ in range(steps):
        td.set("action", torch.rand(B, 1, generator=g) * 10)
        td = env.step(td)["next"]
        ys.append(td["y_meas"].clone())
    return torch.stack(ys)


def test_same_seed_same_rollout_different_seed_differs():
    a, b, c = _random_rollout(3), _random_rollout(3), _random_rollout(4)
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)


def test_step_and_maybe_reset_truncates_at_episode_steps():
    cfg = load(["episode.steps=20"])
    env = make_env(cfg, 3, controller=False, reward=False)
    td = env.reset()
    ks = []
    for _ in range(45):
        td.set("action", torch.ones(3, 1))
        data, td = env.step_and_maybe_reset(td)
        ks.append(int(td["plant", "k"][0]))
        if len(ks) == 20:
            assert bool(data["next", "truncated"].all())
    assert ks[18:21] == [19, 0, 1]


@pytest.mark.parametrize("B", [1, 3])
def test_action_is_plant_input_and_saturates(B):
    cfg = load(["channel=ideal", "plant.tau_std=0.0"])
    env = make_env(cfg, B, controller=False, reward=False)
    td = env.reset()
    td.set("action", torch.full((B, 1), 50.0))
    nxt = env.step(td)["next"]
    assert torch.allclose(nxt["plant", "u"], torch.tensor(10.0))
    assert torch.allclose(nxt["plant", "y"], torch.tensor(0.1 * 1.5 / 2.0 * 10.0))


@pytest.mark.slow  # test_check_env_specs builds the same combinations (without the controller)
def test_all_combinations_build():
    for ch, at, tg in itertools.product(["lossy", "ideal"], ATTACKS, ["sensor", "actuator"]):
        if at not in types_for(tg):
            continue
        env = make_env(load([f"channel={ch}", f"attack={at}", f"attack.target={tg}"]), 2)
        assert env.rollout(3)["next", "reward"].shape == (2, 3, 1)
