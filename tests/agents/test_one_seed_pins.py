"""A single seed's training is the run of the single-seed learner it replaced, bit for bit.

A single seed trains as a seed set of one (:func:`cps_bench.agents.training.train`). The
pins in ``one_seed_pins.json`` were made with the single-seed learners that came before
(``PPO`` and ``DDPG`` on TorchRL's loss modules, at commit 1722b0c) by this file's
``--write``: per case, the SHA-256 of the trained actor and of the observation norm, and the
curves. RL-MPC's observation has 11 features, where a batched matmul of one seed sums the
first layer's weight gradient in another order than ``nn.Linear`` (the set of one runs
``nn.Linear``'s kernels, :func:`cps_bench.agents.stacked.stacked_mlp`).

On the CPU and torch version the pins were made with, the digests must be equal; elsewhere
float32 kernels differ (tests/test_pins.py), and the curves compare to a relative 1e-4.

    PYTHONPATH=<checkout of the learner to pin> python tests/agents/test_one_seed_pins.py --write
"""

from __future__ import annotations

import hashlib
import json
import math
import platform
import sys
import tempfile
from pathlib import Path

import pytest
import torch

PINS = Path(__file__).with_name("one_seed_pins.json")
CASES = {
    "mpc_ppo": ["controller=mpc", "algo=ppo", "debug=smoke", "seed=3"],
    "mpc_ddpg": ["controller=mpc", "algo=ddpg", "debug=smoke", "seed=3"],
}
FAST = ("mpc_ppo",)
TIMING = ("per_s",)  # wall-clock curves


def machine() -> str:
    """The CPU model and torch version: where the digests hold bit for bit."""
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{model} / torch {torch.__version__}"


def _digest(tensors: dict) -> str:
    h = hashlib.sha256()
    for k, v in tensors.items():
        h.update(k.encode())
        h.update(v.detach().contiguous().numpy().tobytes())
    return h.hexdigest()


def run(case: str) -> dict:
    """Train ``case`` with this checkout's ``train``: its digests and curves."""
    from cps_bench.agents.training import train
    from cps_bench.config.schema import load

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as d:
        res = train(load(CASES[case]), job_dir=Path(d))
    curves = {k: v for k, v in res.curves.items() if not any(t in k for t in TIMING)}
    return {
        "frames": res.frames,
        "actor": _digest(res.policy.module.state_dict()),
        "norm": _digest(res.norm_state),
        "curves": {k: [[int(f), float(x)] for f, x in pts] for k, pts in sorted(curves.items())},
    }


def write() -> None:
    pins = {"machine": machine(), "cases": {case: run(case) for case in CASES}}
    text = json.dumps(pins, indent=1)
    for case in pins["cases"].values():  # a curve a line
        for pts in case["curves"].values():
            text = text.replace(json.dumps(pts, indent=1).replace("\n", "\n    "), json.dumps(pts))
    PINS.write_text(text + "\n")
    print(f"wrote {PINS}")


@pytest.mark.parametrize(
    "case", [c if c in FAST else pytest.param(c, marks=pytest.mark.slow) for c in CASES]
)
def test_a_single_seed_trains_as_the_single_seed_learner_did(case):
    pins = json.loads(PINS.read_text())
    want, got = pins["cases"][case], run(case)
    assert got["frames"] == want["frames"]
    assert set(got["curves"]) == set(want["curves"])
    for name, pts in want["curves"].items():
        assert [f for f, _ in got["curves"][name]] == [f for f, _ in pts], name
        for (_, x), (_, y) in zip(got["curves"][name], pts, strict=True):
            assert math.isclose(x, y, rel_tol=1e-4, abs_tol=1e-8), (name, x, y)
    if pins["machine"] == machine():  # the same kernels: every bit
        assert got["curves"] == want["curves"]
        assert (got["actor"], got["norm"]) == (want["actor"], want["norm"])


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        sys.exit(__doc__.strip().splitlines()[-1].strip())
    write()
