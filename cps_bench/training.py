"""Training of the RL controllers on the batched env (the algorithm parts are in cps_bench.agents).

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
the end) hold everything the next iteration depends on: the algorithm's networks,
optimisers and extra state (DDPG: target networks, noise, the replay buffer with
``algo.checkpoint_buffer``), the environment's state (``env.state_dict()``: per-episode
state, observation-norm statistics, its random generator), the collector's carried
observation, the global RNGs, the counters, the curves and the episode statistics.
``train.resume=true`` continues from it up to ``train.total_frames``, and ends with the same
policy, ``policy.pt``, curves and evaluation KPIs as the uninterrupted run (bit for bit;
``tests/agents/test_resume.py``). The loop is :mod:`cps_bench.agents.loop`.

Budget: ``train.total_frames`` defaults to 96 000 frames (conf/config.yaml), 16 envs; one
default run takes about 15-30 s on one core (RL-PID/PPO ~15 s, RL-MPC/DDPG ~25 s). Both
trainers treat the episode's time limit as terminal (``algo.time_limit_terminal``, see
:func:`cps_bench.agents.common.end_at_time_limit`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
from omegaconf import DictConfig
from torchrl.envs import RewardSum

from cps_bench.agents.common import TrainResult
from cps_bench.agents.common import load_policy as _load_policy
from cps_bench.agents.loop import train_loop
from cps_bench.agents.privileged import PrivilegedInfo, is_privileged
from cps_bench.assembly import make_env
from cps_bench.config import Config, to_object
from cps_bench.envs.state import CPSEnv
from cps_bench.registry import ALGOS
from cps_bench.scenarios import training_config

__all__ = ["TrainResult", "load_policy", "make_train_env", "train"]


def make_train_env(cfg: Config, seeds: Sequence[int] | None = None) -> CPSEnv:
    """The training env: ``make_env`` over ``train.attacks`` plus ``RewardSum``, seeded with ``cfg.seed``.

    With ``algo.critic=privileged`` it also writes ``"privileged"`` for the critic
    (:class:`cps_bench.agents.privileged.PrivilegedInfo`).

    With ``seeds`` (a seed set) the batch is ``len(seeds) * train.num_envs`` episodes, group
    ``k`` (episodes ``k * train.num_envs .. (k + 1) * train.num_envs - 1``) being bit for bit
    the training env of ``cfg`` with ``seed=seeds[k]`` (``make_env``'s ``seeds``); its
    normaliser keeps each group's statistics (``controller_of(env).norm.group_state(k)`` is
    seed ``k``'s ``norm_state``).
    """
    E = cfg.train.num_envs
    if seeds is None:
        env = make_env(training_config(cfg), E, attacks=cfg.train.attacks, seed=cfg.seed)
    else:
        env = make_env(training_config(cfg), E, attacks=cfg.train.attacks, seeds=seeds)
    if is_privileged(cfg.algo):
        env.append_transform(PrivilegedInfo(env.batch_size[0]))
    env.append_transform(RewardSum())
    return env


def train(cfg: Config | DictConfig, *, job_dir: Path, tracker=None) -> TrainResult:
    """Train ``cfg.controller`` with the registered ``cfg.algo``; write ``job_dir/policy.pt``.

    Args:
        cfg: the config (validated here if it is a ``DictConfig``); ``algo`` is a registered
            algorithm that trains (not ``none``).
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
    entry = ALGOS[cfg.algo.name]
    if not entry.trains:
        trains = ", ".join(ALGOS.names(trains=True))
        raise ValueError(f"algo={cfg.algo.name!r} is not allowed: train needs one of {trains}")
    return train_loop(
        cfg, entry.impl, job_dir=job_dir, make_env=lambda: make_train_env(cfg), tracker=tracker
    )


def load_policy(path: Path, cfg: Config) -> tuple[torch.nn.Module, dict]:
    """``(deterministic actor, norm_state)`` from ``policy.pt`` (``weights_only=True``).

    Args:
        path: the ``policy.pt`` written by :func:`train`.
        cfg: the run's config; the stored algorithm and controller must match it.
    """
    return _load_policy(Path(path), cfg)
