"""``examples/gym_sb3.py`` at a tiny budget, and :func:`cps_bench.envs.gym.evaluate_agent` on
the env ``gymnasium.make`` returns (wrapped)."""

from __future__ import annotations

import csv
import math
import os
import subprocess
import sys
from pathlib import Path

import gymnasium
import numpy as np
import pytest

from cps_bench.config.schema import load
from cps_bench.envs.gym import CPSGymEnv, adapter, evaluate_agent
from cps_bench.evaluation.evaluate import evaluate

REPO = Path(__file__).resolve().parents[1]
TASK = ["eval.scenarios=[none,fdi]", "eval.heldout=[fdi_act]", "eval.timing_steps=10"]
ROWS = {"none", "fdi", "fdi_act", "all", "all_heldout"}


def _kpis(path: Path) -> dict[str, dict[str, str]]:
    with path.open() as f:
        return {r["scenario"]: r for r in csv.DictReader(f)}


def test_evaluate_agent_takes_the_wrapped_env():
    """``gymnasium.make`` wraps the adapter: the zero action scored through it is the fixed
    controller, bit for bit."""
    env = gymnasium.make("cps_bench/RLPID-v0", overrides=["seed=0", *TASK])
    assert not isinstance(env, CPSGymEnv) and isinstance(adapter(env), CPSGymEnv)
    with pytest.raises(AttributeError):
        env.torchrl_policy  # noqa: B018  (a wrapper: the adapter's methods are on env.unwrapped)
    zero = lambda obs: np.zeros((obs.shape[0], 3), np.float32)  # noqa: E731
    ev = evaluate_agent(env, zero, episodes=2)
    fixed = evaluate(load(["controller=pid", "seed=0", *TASK, "eval.episodes=2"]))
    assert [r["scenario"] for r in ev.rows] == [r["scenario"] for r in fixed.rows]
    assert [r["mse"] for r in ev.rows] == [r["mse"] for r in fixed.rows]
    with pytest.raises(TypeError, match="not a cps_bench gymnasium env"):
        adapter(gymnasium.make("CartPole-v1"))


@pytest.mark.slow  # an SB3 training and two evaluations in a subprocess: make test-slow
def test_the_sb3_example_runs_at_a_tiny_budget(tmp_path):
    pytest.importorskip("stable_baselines3")
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, str(REPO / "examples" / "gym_sb3.py"), "--frames", "64", "--envs", "2",
         "--episodes", "1", "--override", *TASK, "--out", str(out)],
        cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(REPO)},
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    agent, fixed = _kpis(out / "sb3" / "kpis.csv"), _kpis(out / "fixed" / "kpis.csv")
    assert set(agent) == set(fixed) == ROWS
    for rows in (agent, fixed):
        assert all(math.isfinite(float(r["mse"])) and float(r["mse"]) > 0 for r in rows.values())
    table = proc.stdout.split("against the fixed controller", 1)[1].splitlines()[2:]
    printed = {ln.split()[0]: ln.split() for ln in table if ln and not ln.startswith("[")}
    assert set(printed) == ROWS
    for sc, cells in printed.items():  # mse fixed, mse SB3, change: the files' numbers
        b, a = float(fixed[sc]["mse"]), float(agent[sc]["mse"])
        assert float(cells[1]) == pytest.approx(b, rel=1e-3)
        assert float(cells[2]) == pytest.approx(a, rel=1e-3)
        assert cells[3] == f"{100 * (a - b) / abs(b):+.1f}%"
