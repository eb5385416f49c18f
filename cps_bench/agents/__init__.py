"""Training of the RL controllers: PPO and DDPG on the batched env.

The entry point calls :func:`train` and, for evaluation, :func:`load_policy`::

    result = train(cfg, job_dir=job_dir, tracker=tracker)   # writes job_dir/policy.pt
    policy, norm_state = load_policy(result.policy_path, cfg)

The policy is deterministic (PPO: the tanh of the Gaussian mean on the action bounds, the
``ExplorationType.DETERMINISTIC`` action of the trained actor; DDPG: the actor without
noise). It reads ``"observation"`` and writes ``"action"``; call it under
``torch.no_grad()``, no exploration context is needed. Before evaluating, load
``norm_state`` into the evaluation env's controller wrapper and freeze it::

    wrapper.norm.load_state_dict(norm_state)
    wrapper.freeze_norm(True)

Checkpoints (``job_dir/checkpoint.pt``, every ``train.checkpoint_every`` iterations and at
the end) hold networks, optimisers, target networks, counters, the torch RNG state, the
observation-norm statistics, the curves and (DDPG, ``algo.checkpoint_buffer``) the replay
buffer. ``train.resume=true`` continues from it up to ``train.total_frames``. The env
state is not saved: a resumed run starts fresh episodes from an env seeded with
``seed + 7919 * iteration``, so it is reproducible but not bit-identical to an
uninterrupted run.

Budget: ``train.total_frames`` defaults to 96 000 frames (conf/config.yaml), 16 envs; one
default run takes about 15-30 s on one core (RL-PID/PPO ~15 s, RL-MPC/DDPG ~25 s). Both
trainers treat the episode's time limit as terminal (``algo.time_limit_terminal``, see
:func:`cps_bench.agents.common.end_at_time_limit`).
"""

from __future__ import annotations

from pathlib import Path

import torch
from omegaconf import DictConfig

from cps_bench.agents.common import TrainResult
from cps_bench.agents.common import load_policy as _load_policy
from cps_bench.config import Config, to_object

__all__ = ["TrainResult", "load_policy", "train"]


def train(cfg: Config | DictConfig, *, job_dir: Path, tracker=None) -> TrainResult:
    """Train ``cfg.controller`` with ``cfg.algo`` and write ``job_dir/policy.pt``.

    Args:
        cfg: the config (validated here if it is a ``DictConfig``); ``algo`` is ``ppo`` or
            ``ddpg``.
        job_dir: output folder (created if needed); holds ``policy.pt`` and
            ``checkpoint.pt``.
        tracker: optional :class:`cps_bench.tracking.Tracker`; the ``train/*`` curves are
            logged through ``log_metric_series`` at each checkpoint and at the end.

    Returns:
        :class:`TrainResult`.
    """
    cfg = to_object(cfg)
    job_dir = Path(job_dir)
    job_dir.mkdir(parents=True, exist_ok=True)
    name = cfg.algo.name
    if name == "ppo":
        from cps_bench.agents.ppo import train_ppo as fn
    elif name == "ddpg":
        from cps_bench.agents.ddpg import train_ddpg as fn
    else:
        raise ValueError(f"algo={name!r} is not allowed: train needs ppo or ddpg")
    return fn(cfg, job_dir=job_dir, tracker=tracker)


def load_policy(path: Path, cfg: Config) -> tuple[torch.nn.Module, dict]:
    """``(deterministic actor, norm_state)`` from ``policy.pt`` (``weights_only=True``).

    Args:
        path: the ``policy.pt`` written by :func:`train`.
        cfg: the run's config; the stored algorithm and controller must match it.
    """
    return _load_policy(Path(path), cfg)
