"""The evaluation protocol behind the KPI tables.

* evaluation meets other random draws than training (asserted on the draws: plant τ,
  channel noise and dropout, attack noise), the same for every controller;
* the observation normaliser is frozen at the training statistics during evaluation;
* a policy loaded from ``policy.pt`` in a new process reproduces the in-process KPIs exactly.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from cps_bench.agents.training import train
from cps_bench.config.schema import load
from cps_bench.controllers.base import RunningNorm
from cps_bench.envs.draws import Draws
from cps_bench.evaluation.evaluate import evaluate

ROOT = Path(__file__).resolve().parents[2]
TIMING = {
    "step_time_max_ms",
    "step_time_mean_ms",
    "step_time_p99_ms",
    "train_time_s",
    "train_cpu_s",
    "cpu_pct",
}  # wall-clock columns
FLOAT_STREAMS = ("plant.xi", "channel.noise", "channel.drop", "attack.noise")


def smoke(*extra: str):
    return load(["controller=pid", "algo=ppo", "debug=smoke", "eval.timing_steps=5", *extra])


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    torch.set_num_threads(1)
    cfg = smoke()
    return cfg, train(cfg, job_dir=tmp_path_factory.mktemp("ppo"))


class _Log:
    """Every draw of every Draws instance, in call order: ``[(name, tensor)]``."""

    def __init__(self, monkeypatch):
        self.calls: list[tuple[str, torch.Tensor]] = []
        for method in ("uniform", "normal"):
            orig = getattr(Draws, method)

            def patched(draws, name, shape, _orig=orig):
                out = _orig(draws, name, shape)
                self.calls.append((name, out.clone()))
                return out

            monkeypatch.setattr(Draws, method, patched)

    def take(self) -> dict[str, list[torch.Tensor]]:
        """The draws so far per stream name; clears the log."""
        out: dict[str, list[torch.Tensor]] = {}
        for name, value in self.calls:
            out.setdefault(name, []).append(value)
        self.calls = []
        return out


def _as_rows(draws: dict[str, list[torch.Tensor]], name: str) -> set[tuple[float, ...]]:
    return {tuple(v.tolist()) for v in draws.get(name, [])}


def test_evaluation_draws_are_disjoint_from_training_draws(monkeypatch, tmp_path):
    """The per-call draw vectors (same batch size in both phases) never coincide."""
    torch.set_num_threads(1)
    log = _Log(monkeypatch)
    cfg = smoke("train.total_frames=2400", "train.num_envs=4", "eval.episodes=4",
                "eval.scenarios=[none,fdi]", "eval.heldout=[drift_act]")  # fmt: skip
    res = train(cfg, job_dir=tmp_path)
    train_draws = log.take()
    evaluate(cfg, policy=res.policy, norm_state=res.norm_state)
    eval_draws = log.take()
    for name in ("plant.xi", "channel.noise", "channel.drop"):
        tr, ev = _as_rows(train_draws, name), _as_rows(eval_draws, name)
        # plant.xi: one vector per reset; every scenario meets the same plants (paired)
        assert len(tr) >= 3 and len(ev) >= 2, name
        assert not tr & ev, f"{name}: {len(tr & ev)} evaluation draws were training draws"
    # the evaluation plants: every episode's tau differs from every training episode's tau
    p = cfg.plant

    def taus(draws):
        return {p.tau_mean + p.tau_std * (2 * x - 1) for v in draws["plant.xi"] for x in v.tolist()}

    tau_train, tau_eval = taus(train_draws), taus(eval_draws)
    assert len(tau_train) >= 12 and len(tau_eval) >= 4 and not tau_train & tau_eval


def test_evaluation_draws_are_the_same_for_every_controller(monkeypatch):
    """Paired comparisons: the fixed PID and the fixed MPC meet the same plants and channel."""
    log = _Log(monkeypatch)
    evaluate(smoke("algo=none", "episode.steps=60", "attack.timing=fixed", "attack.start=0.2",
                   "attack.end=0.4", "kpi.pre_window=1.0", "kpi.post_delay=1.0",
                   "eval.heldout=[]"))  # fmt: skip
    pid = log.take()
    evaluate(smoke("algo=none", "controller=mpc", "episode.steps=60", "attack.timing=fixed",
                   "attack.start=0.2", "attack.end=0.4", "kpi.pre_window=1.0",
                   "kpi.post_delay=1.0", "eval.heldout=[]"))  # fmt: skip
    mpc = log.take()
    for name in FLOAT_STREAMS:
        assert [v.tolist() for v in pid.get(name, [])] == [v.tolist() for v in mpc.get(name, [])]
    assert len(pid["plant.xi"]) == 6  # one reset per scenario (5) and the timing episode


def test_evaluation_depends_on_the_seed_not_on_the_training_run(trained):
    """Evaluation draws follow the run's seed: another seed gives other KPIs."""
    _, res = trained
    two = ("eval.scenarios=[none,fdi]", "eval.heldout=[]")  # any scenario draws; two suffice
    a = evaluate(smoke(*two), policy=res.policy, norm_state=res.norm_state).all_row
    b = evaluate(smoke(*two), policy=res.policy, norm_state=res.norm_state).all_row
    c = evaluate(smoke(*two, "seed=1"), policy=res.policy, norm_state=res.norm_state).all_row
    assert a["mse"] == b["mse"] and a["mse"] != c["mse"]


def test_evaluation_normalises_with_the_frozen_training_statistics(trained):
    """Every observation the policy sees is (z - mean) / std of the training statistics."""
    cfg, res = trained
    norm = RunningNorm(res.norm_state["sum"].numel())
    norm.load_state_dict(res.norm_state)
    mean = norm.mean.float()[:4]  # z = (y_meas, r, e, u_prev) comes first
    std = norm.std.float()[:4]
    assert float(norm.count) > cfg.train.total_frames  # every training step and reset
    seen = []

    def policy(td):
        seen.append(td.select("observation", "y_meas", ("ref", "r"), ("controller", "u")).clone())
        return res.policy(td)

    before = {k: v.clone() for k, v in res.norm_state.items()}
    ev_cfg = smoke("eval.scenarios=[none,fdi]", "eval.heldout=[fdi_act]")  # any three show it
    evaluate(ev_cfg, policy=policy, norm_state=res.norm_state)
    n_scenarios = len(ev_cfg.eval.scenarios) + len(ev_cfg.eval.heldout)
    assert n_scenarios == 3
    assert len(seen) == n_scenarios * ev_cfg.episode.steps + ev_cfg.eval.timing_steps + 5
    for td in seen:
        y, r, u = td["y_meas"], td["ref", "r"], td["controller", "u"]
        z = torch.stack((y, r, r - y, u), -1)
        want = ((z - mean) / std).clamp(-10, 10)
        torch.testing.assert_close(td["observation"][:, :4], want, atol=1e-5, rtol=1e-5)
    for k, v in res.norm_state.items():
        assert torch.equal(v, before[k]), k


_CHILD = """
import json, sys, torch
torch.set_num_threads(1)
from cps_bench.agents.training import load_policy
from cps_bench.config.schema import load
from cps_bench.evaluation.evaluate import evaluate
cfg = load(json.loads(sys.argv[1]))
policy, norm_state = load_policy(sys.argv[2], cfg)
rows = evaluate(cfg, policy=policy, norm_state=norm_state).rows
print(json.dumps(rows))
"""


# in one process: tests/runner/test_seedset.py, tests/runner/test_reevaluate.py (fast)
@pytest.mark.slow
def test_policy_pt_in_a_new_process_reproduces_the_kpis_exactly(trained):
    cfg, res = trained
    here = evaluate(cfg, policy=res.policy, norm_state=res.norm_state).rows
    overrides = ["controller=pid", "algo=ppo", "debug=smoke", "eval.timing_steps=5"]
    out = subprocess.run(
        [sys.executable, "-c", _CHILD, json.dumps(overrides), str(res.policy_path)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env={**os.environ, "PYTHONHASHSEED": "0"},
        timeout=300,
        check=True,
    )
    there = json.loads(out.stdout.strip().splitlines()[-1])
    assert len(there) == len(here) >= 6
    for a, b in zip(here, there):
        for key, value in a.items():
            if key in TIMING:
                continue
            assert b[key] == value or (value != value and b[key] != b[key]), (a["scenario"], key)
    assert here[-1]["mse"] > 0


def test_kpis_are_computed_on_the_true_output():
    """Under a sensor attack the KPIs score the plant's true output, not what was measured."""
    cfg = smoke("algo=none", "episode.steps=60", "attack.timing=fixed", "attack.start=0.2",
                "attack.end=0.4", "kpi.pre_window=1.0", "kpi.post_delay=1.0", "attack.bias=0.5",
                "eval.heldout=[]")  # fmt: skip
    ev = evaluate(cfg)
    assert np.abs(ev.scenarios[0].arrays["d"]).max() > 0  # under a load too
    for res in ev.scenarios:
        e = res.arrays["r"] - res.arrays["y"]
        assert res.kpis["mse"] == pytest.approx(float(np.mean(e**2)), rel=1e-12)
        assert res.kpis["iae"] == pytest.approx(float(np.abs(e).sum(-1).mean()) * 0.1, rel=1e-12)
    fdi = next(r for r in ev.scenarios if r.scenario == "fdi")
    e_meas = fdi.arrays["r"] - fdi.arrays["y_meas"]
    assert abs(float(np.mean(e_meas**2)) - fdi.kpis["mse"]) > 0.01
    # the logged y is the plant's: y_{k+1} = (1 - Ts/tau) y_k + Ts K / tau (u_k + d_k)
    a = fdi.arrays
    p = cfg.plant
    u_in = a["u"][:, :-1] + a["d"][:, :-1]
    pred = (1 - p.Ts / a["tau"][:, :-1]) * a["y"][:, :-1] + p.Ts * p.K / a["tau"][:, :-1] * u_in
    np.testing.assert_allclose(a["y"][:, 1:], pred, atol=1e-5)
