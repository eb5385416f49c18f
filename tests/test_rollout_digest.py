"""experiments/rollout_digest.py: the digest repeats for the same env and moves with any change."""

from __future__ import annotations

from cps_bench.config.schema import load
from cps_bench.controllers.assembly import make_env
from experiments.rollout_digest import compare, digest, torchrl_step


def _env(*overrides, torchrl=False):
    cfg = load(["episode.steps=30", "channel=lossy", *overrides])
    env = make_env(cfg, 4, attacks=list(cfg.train.attacks))
    return torchrl_step(env) if torchrl else env


def test_digest_repeats_and_the_two_steps_agree():
    a = digest(_env())
    assert a == digest(_env())
    assert a == digest(_env(torchrl=True))  # the env's and TorchRL's step, bit for bit


def test_digest_moves_with_a_parameter_the_seed_or_an_action():
    base = digest(_env())
    assert digest(_env("reward.beta_du=0.11")) != base
    assert digest(_env("seed=1")) != base
    assert digest(_env(), seed=8) != base  # other actions and partial resets


def test_compare_names_moved_and_missing_cases():
    old = {"a": "1", "b": "2", "c": "3"}
    assert compare({"a": "1", "b": "9", "d": "4"}, old) == (["b", "d"], ["c"])
    assert compare(dict(old), old) == ([], [])
    # a file of the two steps' former names
    before = {"x [shortcuts on]": "1", "x [shortcuts off]": "2"}
    assert compare({"x [step]": "1", "x [torchrl step]": "2"}, before) == ([], [])
    assert compare({"x [step]": "1", "x [torchrl step]": "3"}, before) == (["x [torchrl step]"], [])
