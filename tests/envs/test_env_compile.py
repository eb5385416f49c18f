"""TorchRL's ``compile`` of the environment's step is refused with the reason, both ways."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import Compose

from cps_bench.config.schema import load
from cps_bench.controllers.assembly import make_env
from cps_bench.envs.step import CPSEnv


def test_compile_is_refused_and_the_env_still_steps():
    cfg = load(["episode.steps=10"])
    env = make_env(cfg, 2)
    with pytest.raises(NotImplementedError, match=r"CPSEnv\.compile: .*other observations"):
        env.compile(warmup=4)
    assert "_compiled_step_and_maybe_reset" not in env.__dict__
    td = env.reset()
    td.set("action", torch.zeros(2, env.action_spec.shape[-1]))
    out, _ = env.step_and_maybe_reset(td)
    assert out["next", "reward"].shape == (2, 1)


@pytest.mark.parametrize("arg", [True, {"warmup": 4}])
def test_compile_at_construction_is_refused(arg):
    plant = make_env(load(["episode.steps=10"]), 2).base_env
    with pytest.raises(NotImplementedError, match=r"CPSEnv\.compile"):
        CPSEnv(plant, Compose(), compile=arg)
    env = CPSEnv(plant, Compose(), compile=False)  # asking for no compile is fine
    assert env.reset()["plant", "y"].shape == (2,)
