"""algo.compile=true (PPO's update under torch.compile) trains the policy eager training gives.

torch.compile can lose state updates silently (a Python float attribute made dynamic, an
in-place ``add_`` on a 0-dim float64 buffer: docs/history.md), so the compiled update is
checked against the eager one on the same seed: the same frames and, within float32
rounding of a different kernel, the same parameters and losses (a smoke run moves the
weights by far more than the tolerance, so a lost optimiser or gradient update fails).
Slow: the compile takes about 20 s.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import pytest
import torch

from cps_bench.agents.training import train
from cps_bench.config.schema import load
from cps_bench.envs.draws import seed_everything


def _train(compile_: bool):
    cfg = load(["controller=pid", "algo=ppo", "debug=smoke", f"algo.compile={compile_}"])
    seed_everything(cfg.seed)
    with tempfile.TemporaryDirectory() as tmp:
        return train(cfg, job_dir=Path(tmp))


@pytest.mark.slow
def test_compiled_update_trains_the_eager_policy():
    eager, compiled = _train(False), _train(True)
    assert compiled.frames == eager.frames
    a, b = eager.policy.state_dict(), compiled.policy.state_dict()
    assert list(a) == list(b)
    for k in a:
        torch.testing.assert_close(b[k], a[k], rtol=1e-5, atol=1e-6, msg=f"policy {k}")
    for name in ("train/loss_objective", "train/loss_critic", "train/loss_entropy"):
        fa, va = zip(*eager.curves[name])
        fb, vb = zip(*compiled.curves[name])
        assert fa == fb, name
        torch.testing.assert_close(torch.tensor(vb), torch.tensor(va), rtol=1e-4, atol=1e-6)
