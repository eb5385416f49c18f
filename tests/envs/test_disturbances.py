"""Load disturbances and setpoint schedules: the draws by hand, masked resets, bad input."""

from __future__ import annotations

import math

import pytest
import torch

from cps_bench.config.registry import PLANTS
from cps_bench.config.schema import ConfigError, load
from cps_bench.controllers.assembly import make_env
from cps_bench.envs.plants import nominal_gain
from tests.oracle import ScriptedDraws, make_streams

N, B = 300, 6


def _env(plant: str, *extra: str, seed: int = 0):
    cfg = load([f"plant={plant}", "channel=ideal", f"episode.steps={N}", *extra])
    dims = 2 if plant == "second_order" else 0  # its two time constants
    streams = make_streams(
        4, B, max_delay=2, n_types=1, seed=seed, n_steps=N, plant_dims=dims,
        ref_changes=cfg.episode.ref_changes,
    )  # fmt: skip
    draws = ScriptedDraws(streams)
    env = make_env(cfg, B, controller=False, reward=False, dtype=torch.float64, draws=draws)
    return cfg, env, streams


@pytest.mark.parametrize("plant", PLANTS.names())
def test_load_steps_by_hand(plant):
    """Arrivals where the scripted uniform is below 1 - exp(-λ Ts); the level ± U[min, max]
    from then on; divided by the plant's nominal gain (input units)."""
    cfg, env, s = _env(plant, "disturbance=step", "disturbance.step.rate=0.5")
    env.reset()
    p, Ts = cfg.disturbance.step, cfg.plant.Ts
    table = env.base_env.disturbance.table
    prob = 1.0 - math.exp(-p.rate * Ts)
    gain = nominal_gain(cfg.plant)
    for b in range(B):
        arrive = s["disturbance.step.arrive"][0, b] < prob
        assert int(arrive.sum()) > 0  # about N (1 - e^-0.05) = 15 arrivals
        level, want = 0.0, []
        for k in range(N):
            if arrive[k]:
                a = p.amp_min + (p.amp_max - p.amp_min) * float(s["disturbance.step.amp"][0, b, k])
                level = -a if float(s["disturbance.step.sign"][0, b, k]) < 0.5 else a
            want.append(level / gain)
        torch.testing.assert_close(table[b, :N], torch.tensor(want, dtype=torch.float64))
        changes = (table[b, 1:N] != table[b, : N - 1]).sum()
        assert int(changes) <= int(arrive.sum())  # a step to the same sign and size is rare
        mags = table[b, :N].abs() * gain
        on = mags > 0
        assert bool(((mags[on] >= p.amp_min - 1e-12) & (mags[on] <= p.amp_max + 1e-12)).all())
    assert not torch.equal(table[0], table[1])  # every episode its own loads


@pytest.mark.parametrize("plant", PLANTS.names())
def test_random_walk_by_hand(plant):
    cfg, env, s = _env(plant, "disturbance=walk", "disturbance.walk.tau=2.0")
    env.reset()
    p, Ts = cfg.disturbance.walk, cfg.plant.Ts
    phi = math.exp(-Ts / p.tau)
    c = p.sigma * math.sqrt(1 - phi * phi)
    gain = nominal_gain(cfg.plant)
    table = env.base_env.disturbance.table
    for b in range(B):
        w, want = 0.0, [0.0]
        for k in range(N):
            w = phi * w + c * float(s["disturbance.walk.xi"][0, b, k])
            want.append(w / gain)
        torch.testing.assert_close(table[b], torch.tensor(want, dtype=torch.float64))


def test_the_load_enters_at_the_input_after_saturation_and_is_in_the_output():
    cfg, env, _ = _env("lpv", "disturbance=step", "disturbance.step.rate=2.0", "plant.tau_std=0")
    td = env.reset()
    a, b = 1 - cfg.plant.Ts / 2.0, cfg.plant.Ts * 1.5 / 2.0
    table = env.base_env.disturbance.table
    for k in range(40):
        y = td["plant", "y"]
        td = env.step(td.set("action", torch.full((B, 1), 20.0, dtype=torch.float64)))["next"]
        assert torch.equal(td["plant", "d"], table[:, k])  # the load that acted with u_k
        assert torch.equal(td["plant", "u"], torch.full((B,), 10.0, dtype=torch.float64))
        torch.testing.assert_close(td["plant", "y"], a * y + b * (10.0 + table[:, k]))


@pytest.mark.parametrize("plant", PLANTS.names())
def test_random_reference_by_hand_and_masked_resets(plant):
    cfg, env, s = _env(plant, "episode.ref_changes=4")
    lo, hi = cfg.plant.r_range
    td = env.reset()
    ref = env.base_env.reference.table
    for b in range(B):
        levels = [lo + (hi - lo) * float(v) for v in s["reference.levels"][0, b]]
        at = [1 + int(float(v) * (N - 1)) for v in s["reference.times"][0, b]]
        want = [levels[sum(a <= k for a in at)] for k in range(N + 1)]
        torch.testing.assert_close(ref[b], torch.tensor(want, dtype=torch.float64))
        assert len(set(want)) == len(set(at)) + 1  # a level per distinct change time, +1
    assert float(td["ref", "r"][0]) == float(ref[0, 0])
    # a masked reset draws new schedules and loads for the masked episodes only
    dist_before = env.base_env.disturbance.table.clone()
    ref_before = ref.clone()
    mask = torch.tensor([True, False, True, False, False, True])
    from tensordict import TensorDict

    env.reset(TensorDict({"_reset": mask.unsqueeze(-1)}, [B]))
    ref_after = env.base_env.reference.table
    dist_after = env.base_env.disturbance.table
    assert torch.equal(ref_after[~mask], ref_before[~mask])
    assert torch.equal(dist_after[~mask], dist_before[~mask])
    assert not torch.equal(ref_after[mask], ref_before[mask])
    assert not torch.equal(dist_after[mask], dist_before[mask])
    levels = [lo + (hi - lo) * float(v) for v in s["reference.levels"][1, 0]]  # the 2nd draw
    assert float(ref_after[0, 0]) == pytest.approx(levels[0], abs=1e-12)


def test_the_paper_reference_and_no_load_draw_nothing():
    cfg, env, s = _env("lpv", "episode.reference=paper", "disturbance=none")
    env.reset()
    calls = env.base_env.draws.calls
    assert not any(n.startswith(("reference.", "disturbance.")) for n in calls), calls
    assert env.base_env.reference.table[0, :50].eq(1.0).all()
    assert env.base_env.reference.table[0, 50:].eq(2.0).all()


@pytest.mark.parametrize(
    ("overrides", "key", "words"),
    [
        (["disturbance.step.amp_max=-0.1"], "disturbance.step.amp_max", "must be >= 0"),
        (["disturbance.step.amp_min=nan"], "disturbance.step.amp_min", "finite"),
        (["disturbance.walk.sigma=inf"], "disturbance.walk.sigma", "finite"),
        (["disturbance.walk.sigma=-1"], "disturbance.walk.sigma", "must be >= 0"),
        (["disturbance.walk.tau=0"], "disturbance.walk.tau", "must be > 0"),
        (["disturbance.step.rate=0"], "disturbance.step.rate", "no load step would ever arrive"),
        (["disturbance.step.amp_min=0.9"], "disturbance.step.amp_min", "the range is empty"),
        (["disturbance.kinds=[step,gust]"], "disturbance.kinds", "one of step, walk"),
        (["plant=tank", "plant.r_range=[0.5,80.0]"], "plant.r_range", "can hold at rest"),
        (["plant.r_range=[-1.0,2.0]"], "plant.r_range", "can hold at rest"),
        (["plant.r_range=[2.0,1.0]"], "plant.r_range", "min <= max"),
        (["episode.reference=sometimes"], "episode.reference", "one of paper, random"),
        (["episode.ref_changes=-1"], "episode.ref_changes", "must be in 0.."),
    ],
)
def test_bad_disturbance_and_reference_input_names_the_key(overrides, key, words):
    with pytest.raises(ConfigError) as exc:
        load(overrides)
    assert exc.value.key == key, str(exc.value)
    msg = str(exc.value)
    assert msg.startswith(f"{key}=") and words in msg and "\n" not in msg
