"""Random attack timing, magnitudes drawn per training episode, held-out scenarios, replay."""

from __future__ import annotations

import csv
import subprocess
import sys

import numpy as np
import pytest
import torch

from cps_bench.agents.training import make_train_env
from cps_bench.config import scenarios
from cps_bench.config.schema import ConfigError, load, trained_attacks
from cps_bench.controllers.assembly import make_env
from cps_bench.envs.attacks import Attack
from cps_bench.evaluation import kpi
from cps_bench.evaluation.evaluate import evaluate, run_scenario, write_csvs


def _attack(env) -> Attack:
    return next(t for t in env.transform if isinstance(t, Attack))


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("overrides", "key", "words"),
    [
        (["attack.onset_min=1.5"], "attack.onset_min", "must be in [0, 1]"),
        (["attack.duration_max=-0.1"], "attack.duration_max", "must be in [0, 1]"),
        (["attack.duration_min=0.3"], "attack.duration_min", "the range is empty"),
        (["attack.onset_min=0.7"], "attack.onset_min", "the range is empty"),
        (["attack.onset_max=0.8"], "attack.duration_max", "runs past the end of the episode"),
        (["attack.bias_range=[0.8,0.2]"], "attack.bias_range", "min <= max"),
        (["attack.gain_range=[10.0]"], "attack.gain_range", "[min, max]"),
        (["eval.heldout=[fdi_huge]"], "eval.heldout", "one of fdi_strong"),
        (
            ["train.attacks=[fdi,replay]", "attack.onset_min=0.3"],
            "eval.heldout",
            "must not be trained on",
        ),  # fmt: skip
        (["attack.timing=sometimes"], "attack.timing", "one of random, fixed"),
        (["train.magnitudes=big"], "train.magnitudes", "one of nominal, random"),
        (
            ["attack=replay", "attack.onset_min=0.1"],
            "attack.onset_min",
            "replay records one window length",
        ),  # fmt: skip
        # the held-out replay starts its onsets at 0.3, past this onset range
        (["attack.onset_max=0.2"], "eval.heldout", "cannot run with this attack config"),
    ],
)
def test_bad_input_names_the_key(overrides, key, words):
    with pytest.raises(ConfigError) as exc:
        load(overrides)
    assert exc.value.key == key
    msg = str(exc.value)
    assert msg.startswith(f"{key}=") and words in msg and "\n" not in msg


def test_bad_input_on_the_command_line_is_one_line():
    proc = subprocess.run(
        [sys.executable, "-m", "cps_bench.run", "attack.onset_min=0.7", "tracking.enabled=false"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert lines == [
        "error: attack.onset_min=0.7 is not allowed: must be <= attack.onset_max=0.6 "
        "(the range is empty)"
    ]


# --------------------------------------------------------------------------- held out


def test_heldout_scenarios_are_never_trained_on():
    cfg = load([])
    assert set(cfg.eval.heldout) == set(scenarios.DEFAULT_HELDOUT)
    assert not set(cfg.eval.heldout) & set(cfg.train.attacks)
    assert set(cfg.train.attacks) <= set(trained_attacks()) and "replay" not in cfg.train.attacks
    for name in cfg.eval.heldout:
        sc = scenarios.get(name)
        assert sc.heldout and (sc.fields or sc.attack not in cfg.train.attacks), name
    assert not scenarios.get("fdi").heldout and scenarios.get("fdi").fields == {}


def test_scenario_config():
    cfg = load([])
    s = scenarios.scenario_config(cfg, "fdi_strong")
    assert (s.attack.name, s.attack.bias, s.attack.target) == ("fdi", 1.0, "sensor")
    s = scenarios.scenario_config(cfg, "dos_act")
    assert (s.attack.name, s.attack.target) == ("dos", "actuator")
    s = scenarios.scenario_config(cfg, "fdi_long")
    assert s.attack.duration_min == s.attack.duration_max == 0.4
    assert (s.attack.start, s.attack.end) == (0.4, 0.8)  # the fixed-timing version
    assert scenarios.scenario_config(cfg, "drift").attack.rate == cfg.attack.rate == 0.1


# --------------------------------------------------------------------------- timing


def test_fixed_timing_is_the_papers_window():
    cfg = load(["attack=fdi", "attack.timing=fixed", "channel=ideal"])
    env = make_env(cfg, 5, controller=False, reward=False)
    att = _attack(env)
    env.reset()
    assert att.k_a.tolist() == [150] * 5 and att.k_b.tolist() == [210] * 5
    td = env.rollout(299, break_when_any_done=False)
    active = td["next", "attack", "active"][0]
    k = td["next", "plant", "k"][0]
    assert torch.equal(active, (k >= 150) & (k < 210))


def test_random_windows_per_episode_in_evaluation():
    cfg = load(["controller=pid", "eval.episodes=8", "eval.heldout=[]"])
    res = run_scenario(cfg, "fdi", policy=None, norm_state=None, seed=5)
    k_a, k_b = res.arrays["k_a"], res.arrays["k_b"]
    assert len(set(k_a.tolist())) >= 6 and len(set((k_b - k_a).tolist())) >= 5
    assert k_a.min() >= 15 and k_a.max() <= 180 and (k_b - k_a).min() >= 29  # onset 0.05-0.6
    assert (k_b - k_a).max() <= 76
    # the ground-truth flag is each episode's own window
    k = np.arange(cfg.episode.steps)
    flag = (k[None, :] >= k_a[:, None]) & (k[None, :] < k_b[:, None])
    np.testing.assert_array_equal(res.arrays["attack"] > 0, flag)
    # the KPIs are computed on each episode's own window
    own = kpi.episode_kpis(
        res.arrays["r"], res.arrays["y"], res.arrays["u"], Ts=0.1, k_a=k_a, k_b=k_b
    )
    assert own == res.kpis
    # the none scenario gets the same drawn windows (AdC and ReI defined there too)
    none = run_scenario(cfg, "none", policy=None, norm_state=None, seed=5)
    assert np.array_equal(none.arrays["k_a"], k_a) and not none.arrays["attack"].any()


def test_trajectories_csv_carries_each_episodes_window(tmp_path):
    cfg = load(["controller=pid", "eval.episodes=3", "eval.scenarios=[fdi]", "eval.heldout=[]"])
    result = evaluate(cfg)
    traj, _ = write_csvs(result, tmp_path)
    res = result.scenarios[0]
    with traj.open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["scenario"] == "fdi"]
    for e in range(3):
        mine = [r for r in rows if int(r["episode"]) == e]
        assert {(int(r["k_a"]), int(r["k_b"])) for r in mine} == {
            (int(res.arrays["k_a"][e]), int(res.arrays["k_b"][e]))
        }
        k_a, k_b = int(mine[0]["k_a"]), int(mine[0]["k_b"])
        assert [int(r["attack"]) for r in mine] == [int(k_a <= k < k_b) for k in range(300)]


# --------------------------------------------------------------------------- magnitudes


def _magnitudes(att: Attack) -> dict[str, np.ndarray]:
    """Per-episode ``rate`` (drift), ``gain`` (noise), ``bias`` (fdi) of an Attack's effects."""
    out = {}
    for eff in att.effects:
        if eff.ctx.name not in ("drift", "noise", "fdi"):
            continue
        for name in ("rate", "gain", "bias"):
            if name in dict(eff.named_buffers()):
                out[name] = getattr(eff, name).numpy().copy()
    return out


def test_training_draws_magnitudes_per_episode_evaluation_is_nominal():
    cfg = load(["controller=pid", "train.num_envs=256"])
    env = make_train_env(cfg)
    env.reset()
    m = _magnitudes(_attack(env))
    rate, gain, bias = m["rate"], m["gain"], m["bias"]
    assert rate.min() >= 0.05 and rate.max() <= 0.2 and np.unique(rate).size == 256
    assert gain.min() >= 10.0 and gain.max() <= 30.0 and gain.std() > 4.0
    assert np.abs(bias).min() >= 0.2 and np.abs(bias).max() <= 0.8
    assert 0.35 < (bias > 0).mean() < 0.65  # either sign
    ev = make_env(load(["controller=pid"]), 4, attacks=["drift", "noise", "fdi"])
    ev.reset()
    m = _magnitudes(_attack(ev))
    assert m["rate"].tolist() == [0.1] * 4 and m["bias"].tolist() == [0.5] * 4
    nominal = make_train_env(load(["controller=pid", "train.magnitudes=nominal"]))
    nominal.reset()
    assert _magnitudes(_attack(nominal))["gain"].tolist() == [20.0] * 16


# --------------------------------------------------------------------------- replay


def _replay_rollout(target: str, B: int = 4):
    """Open loop (no controller) with a ramp input, replay vs no attack, same seed."""
    out = {}
    for name in ("none", "replay"):
        # the windows of replay's onsets (from 0.3) for both
        cfg = load([f"attack={name}", f"attack.target={target}", "channel=lossy",
                    "attack.onset_min=0.3"])  # fmt: skip
        env = make_env(cfg, B, controller=False, reward=False, seed=3, dtype=torch.float64)
        keys = ("plant", "y_meas", "attack")
        td = env.reset()
        rows = [td.select(*keys).clone()]
        for k in range(299):
            td.set("action", torch.full((B, 1), 0.02 * k, dtype=torch.float64))
            td = env.step(td)["next"]
            rows.append(td.select(*keys).clone())
        att = _attack(env)
        out[name] = (torch.stack(rows, 1), att.k_a.numpy(), att.k_b.numpy())
    return out


def test_replay_plays_back_the_recorded_sensor_samples():
    out = _replay_rollout("sensor")
    clean, (att, k_a, k_b) = out["none"][0], out["replay"]
    assert np.array_equal(out["none"][1], k_a)  # same seed, same windows
    ym_clean, ym = clean["y_meas"].numpy(), att["y_meas"].numpy()
    for b in range(len(k_a)):
        a, c = int(k_a[b]), int(k_b[b])
        L = c - a
        # inside the window: exactly the values transmitted L steps before
        np.testing.assert_array_equal(ym[b, a:c], ym_clean[b, a - L : c - L])
        np.testing.assert_array_equal(ym[b, :a], ym_clean[b, :a])  # untouched elsewhere
        np.testing.assert_array_equal(ym[b, c:], ym_clean[b, c:])
        assert not np.array_equal(ym[b, a:c], ym_clean[b, a:c])  # the ramp moved on
    flag = att["attack", "active"].numpy()
    k = np.arange(300)
    np.testing.assert_array_equal(flag, (k >= k_a[:, None]) & (k < k_b[:, None]))


def test_replay_plays_back_the_recorded_actuator_commands():
    out = _replay_rollout("actuator")
    att, k_a, k_b = out["replay"]
    u = att["plant", "u"].numpy()  # applied input of step k (in the row after it)
    cmd = 0.02 * np.arange(299)  # the commanded ramp (inside the plant's bounds)
    for b in range(len(k_a)):
        a, c = int(k_a[b]), int(k_b[b])
        L = c - a
        applied = u[b, 1:]  # row k+1 holds the input applied at step k
        np.testing.assert_allclose(applied[a:c], cmd[a - L : c - L], rtol=0, atol=1e-12)
        np.testing.assert_allclose(applied[:a], cmd[:a], rtol=0, atol=1e-12)
        np.testing.assert_allclose(applied[c:], cmd[c:], rtol=0, atol=1e-12)


# --------------------------------------------------------------------------- rows


def test_kpis_rows_all_is_in_distribution_and_all_heldout():
    cfg = load(
        ["controller=pid", "eval.episodes=2", "eval.scenarios=[none,fdi]"]
        + ["eval.heldout=[fdi_strong,replay]"]
    )
    rows = {r["scenario"]: r for r in evaluate(cfg).rows}
    assert list(rows) == ["none", "fdi", "fdi_strong", "replay", "all", "all_heldout"]
    for key in ("mse", "rei", "rei_rel", "t_rec_s"):
        assert rows["all"][key] == pytest.approx((rows["none"][key] + rows["fdi"][key]) / 2)
        assert rows["all_heldout"][key] == pytest.approx(
            (rows["fdi_strong"][key] + rows["replay"][key]) / 2
        )
    assert rows["fdi_strong"]["mse"] > rows["fdi"]["mse"]  # twice the bias, same draws
