"""The benchmark's TorchRL floor (experiments/env_floor.py) has the real environment's keys and specs.

``benchmarks/bench_env.py`` reads the floor as what any environment with these keys pays
through TorchRL's public step; that holds only if its specs, its step's keys and its resets
are those of ``make_env``'s environment.
"""

from __future__ import annotations

import pytest
import torch

from cps_bench.config.schema import load
from cps_bench.controllers.assembly import make_env
from experiments.env_floor import floor_env, floor_transformed_env
from experiments.numpy_env import PAPER_TASK


def _keys(td) -> set:
    return set(td.keys(True, True))


@pytest.mark.parametrize("build", [floor_env, floor_transformed_env])
def test_floor_has_the_envs_keys_specs_and_resets(build):
    N = 10
    cfg = load(["controller=pid", "reward=lya", f"episode.steps={N}", *PAPER_TASK])
    env = make_env(cfg, 3, attacks=cfg.train.attacks)
    floor = build(make_env(cfg, 3, attacks=cfg.train.attacks), N)
    assert floor.observation_spec == env.observation_spec
    assert floor.action_spec == env.action_spec
    assert floor.full_done_spec == env.full_done_spec
    assert floor.reward_spec == env.reward_spec
    if build is floor_transformed_env:
        assert len(floor.transform) == len(env.transform)
    td, ftd = env.reset(), floor.reset()
    assert _keys(ftd) == _keys(td)
    for i in range(2 * N):
        a = env.action_spec.rand()
        td.set("action", a)
        ftd.set("action", a.clone())
        out, td = env.step_and_maybe_reset(td)
        fout, ftd = floor.step_and_maybe_reset(ftd)
        assert _keys(fout) == _keys(out)
        assert _keys(ftd) == _keys(td)
        assert torch.equal(fout["next", "done"], out["next", "done"]), i  # done at step N
