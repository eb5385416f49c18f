"""Training learns: a short fixed-seed run beats the controller it starts from.

The problem is the smallest one that truly learns: RL-PID on the ideal channel, no attack,
100-step episodes (the reference step at 5 s is inside them), 8 parallel episodes and
8,000 frames, with the paper's formulation pinned (gain increments, the paper's
observation and reward, a critic on the actor's observation): with the project's newer
defaults (residual gains, extended observation, tracking-cost reward, privileged critic)
this budget gives only 0.90-0.93 of the fixed MSE for PPO (seeds 0-3), too close to any
margin. The trained deterministic policy and the zero action (= the fixed PID it
starts from) are scored by :func:`cps_bench.evaluation.evaluate.evaluate` on the same 16 evaluation
episodes (evaluation seeds); the test asks for at least 10 % lower MSE of the true error.

Why 10 % is a safe margin: with this budget, seeds 0-5 gave trained/fixed MSE ratios of
0.64-0.74 for PPO and seeds 0-3 gave 0.57-0.72 for DDPG (docs/testing.md), and the run here
is seed 0 (0.685 and 0.60), bit-reproducible on one thread. These ratios are of the paper's
setup (incremented gains, paper observation and reward), which the test pins: with the
defaults (residual gains within a factor 2 of the start, extended observation, explicit
tracking cost) this no-attack problem gives PPO 0.905 at seed 0. A run whose optimiser never steps
(PPO), or whose actor never steps (DDPG), keeps its initial near-zero action and scores a
ratio of about 1.0, which fails.
"""

from __future__ import annotations

import pytest
import torch

from cps_bench.agents.training import load_policy, train
from cps_bench.config.schema import load
from cps_bench.evaluation.evaluate import evaluate

MARGIN = 0.9  # trained MSE must be below MARGIN x the fixed controller's MSE

SMALL = [
    "controller=pid",
    "channel=ideal",
    "train.attacks=[none]",
    "eval.scenarios=[none]",
    "episode.steps=100",
    "attack.timing=fixed",  # the windows these numbers were measured with
    "attack.start=0.3",
    "attack.end=0.5",
    "eval.heldout=[]",
    "train.num_envs=8",
    "train.total_frames=8000",
    "train.progress=false",
    "eval.episodes=16",
    "eval.timing_steps=5",
    "seed=0",
    # the paper's task (one reference step, no load) and formulation (module docstring)
    "episode.reference=paper",
    "disturbance=none",
    "controller.action_mode=increment",
    "controller.obs=paper",
    "controller.obs_clock=true",
    "reward.cost=0.0",
    "reward.du_penalty=abs",
    "reward.shaping_gamma=1.0",
]
ALGO = {
    "ppo": [
        "algo=ppo",
        "algo.frames_per_batch=800",
        "algo.minibatch_size=200",
        "algo.critic=actor_obs",
    ],
    "ddpg": [
        "algo=ddpg",
        "algo.frames_per_batch=160",
        "algo.warmup_frames=1600",
        "algo.obs_norm=stored",
        "algo.critic=actor_obs",
    ],
}


@pytest.mark.parametrize("algo", ["ppo", pytest.param("ddpg", marks=pytest.mark.slow)])
def test_trained_policy_beats_the_fixed_controller(algo, tmp_path):
    torch.set_num_threads(1)
    cfg = load([*SMALL, *ALGO[algo]])
    res = train(cfg, job_dir=tmp_path)
    assert res.frames == 8000
    fixed = evaluate(cfg).all_row["mse"]
    trained = evaluate(cfg, policy=res.policy, norm_state=res.norm_state).all_row["mse"]
    assert 0.10 < fixed < 0.20  # the fixed PID's error on these episodes (0.139)
    assert trained < MARGIN * fixed, f"{algo}: trained mse {trained:.4f} vs fixed {fixed:.4f}"
    # the policy saved in policy.pt is the one that learned
    policy, norm_state = load_policy(res.policy_path, cfg)
    again = evaluate(cfg, policy=policy, norm_state=norm_state).all_row["mse"]
    assert again == trained
