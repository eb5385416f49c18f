"""Training of the RL controllers on the batched env (the algorithm parts are in cps_bench.agents).

The entry point calls :func:`train` and, for evaluation, :func:`load_policy`::

    result = train(cfg, job_dir=job_dir, tracker=tracker)   # writes job_dir/policy.pt
    policy, norm_state = load_policy(result.policy_path, cfg)

or, for the seeds of one configuration at once (a seed set, :func:`train_seeds`)::

    results = train_seeds(cfg, seeds, job_dirs, trackers)   # one policy.pt per job dir

Both are one run of the one training loop (:mod:`cps_bench.agents.loop`) with the one
learner of ``cfg.algo`` (:mod:`cps_bench.agents.ppo`, :mod:`cps_bench.agents.ddpg`): a
single seed is a set of one. The policy is deterministic (PPO: the tanh of the Gaussian
mean on the action bounds, the ``ExplorationType.DETERMINISTIC`` action of the trained
actor; DDPG: the actor without noise). It reads ``"observation"`` and writes ``"action"``;
call it under ``torch.no_grad()``, no exploration context is needed. Before evaluating, load
``norm_state`` into the evaluation env's controller wrapper and freeze it::

    wrapper.norm.load_state_dict(norm_state)
    wrapper.freeze_norm(True)

Checkpoints (``job_dir/checkpoint.pt`` of a single run, ``<set dir>/checkpoint.pt`` of a
set; every ``train.checkpoint_every`` iterations and at the end) hold everything the next
iteration depends on: the algorithm's networks, optimisers, the seeds' generators and extra
state (DDPG: target networks, noise, the replay storage with ``algo.checkpoint_buffer``),
the environment's state (``env.state_dict()``: per-episode state, observation-norm
statistics, its random generator), the collector's carried observation, the global RNGs,
the counters, the curves and the episode statistics of every seed. ``train.resume=true``
continues from it up to ``train.total_frames``, and ends with the same policy,
``policy.pt``, curves and evaluation KPIs as the uninterrupted run (bit for bit;
``tests/agents/test_resume.py``).

Budget: ``train.total_frames`` defaults to 96 000 frames (conf/config.yaml), 16 envs; one
default run takes about 15-30 s on one core (RL-PID/PPO ~15 s, RL-MPC/DDPG ~25 s). Both
trainers treat the episode's time limit as terminal (``algo.time_limit_terminal``, see
:func:`cps_bench.agents.common.end_at_time_limit`) only when the critic sees the time (the
privileged critic, or ``controller.obs_clock=true``); otherwise it is a truncation that
bootstraps (:func:`cps_bench.agents.privileged.time_limit_terminal`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
from omegaconf import DictConfig
from torchrl.envs import RewardSum

from cps_bench.agents.common import TrainResult
from cps_bench.agents.common import load_policy as _load_policy
from cps_bench.agents.loop import SeedSet, train_loop
from cps_bench.agents.privileged import PrivilegedInfo, is_privileged
from cps_bench.config.registry import ALGOS
from cps_bench.config.scenarios import training_config
from cps_bench.config.schema import Config, to_object
from cps_bench.controllers.assembly import make_env
from cps_bench.envs.step import CPSEnv

__all__ = ["TrainResult", "load_policy", "make_train_env", "train", "train_seeds"]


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
    """Train ``cfg.controller`` with the registered ``cfg.algo`` on seed ``cfg.seed``; write
    ``job_dir/policy.pt``: :func:`train_seeds` of the set of one, ``[cfg.seed]``, on the
    training env of ``cfg`` (checkpoint in ``job_dir``).

    Args:
        cfg: the config (validated here if it is a ``DictConfig``); ``algo`` is a registered
            algorithm that trains (not ``none``).
        job_dir: output folder (created if needed); holds ``policy.pt`` and
            ``checkpoint.pt``.
        tracker: optional :class:`cps_bench.records.tracking.Tracker`; the ``train/*`` curves are
            logged through ``log_metric_series`` at each checkpoint and at the end.

    Returns:
        :class:`TrainResult`.
    """
    cfg = to_object(cfg)
    job_dir = Path(job_dir)
    (result,) = train_seeds(cfg, [cfg.seed], [job_dir], [tracker], set_dir=job_dir,
                            make_env=lambda: make_train_env(cfg))  # fmt: skip
    return result


def _trained_entry(cfg: Config):
    entry = ALGOS[cfg.algo.name]
    if not entry.trains:
        trains = ", ".join(ALGOS.names(trains=True))
        raise ValueError(f"algo={cfg.algo.name!r} is not allowed: train needs one of {trains}")
    return entry


def train_seeds(
    cfg: Config | DictConfig,
    seeds: list[int],
    job_dirs: list[Path],
    trackers: list | None = None,
    *,
    set_dir: Path | None = None,
    make_env=None,
) -> list[TrainResult]:
    """Train the seeds ``seeds`` of one configuration at once, in this process; one
    ``policy.pt`` per seed (``job_dirs[k]``).

    The seeds are a batch dimension: one env of ``len(seeds) * train.num_envs`` episodes
    (group ``k`` draws what seed ``seeds[k]``'s own training env draws, with its own
    observation norm) and the algorithm's learner with every network parameter stacked
    per seed (:mod:`cps_bench.agents.stacked`), seed ``k`` starting from the networks
    ``seed_everything(seeds[k])`` gives and drawing its exploration noise, minibatch
    permutations and replay indices from a generator of its own. Seed ``k`` follows the
    updates of :func:`train` with ``seed=seeds[k]`` (equal to float32 rounding, the batched
    matmuls of several seeds sum in another order; over a run the rounding differences
    grow, as any reordering of float sums does).

    Args:
        cfg: the configuration (its ``seed`` is not used); ``algo`` trains.
        seeds: distinct non-negative seeds.
        job_dirs: one output folder per seed (created if needed).
        trackers: None or one tracker (or None) per seed for its ``train/*`` curves.
        set_dir: the run's checkpoint folder (``checkpoint.pt``); default ``job_dirs[0]``
            for one seed, ``job_dirs[0].parent / "seedset"`` for several.
        make_env: ``make_env()`` builds the training env; default
            ``make_train_env(cfg, seeds=seeds)``.

    Returns:
        One :class:`TrainResult` per seed, in the order of ``seeds``:
        ``load_policy(result.policy_path, cfg with seed=seeds[k])`` gives seed ``k``'s
        deterministic actor and norm state. ``train_time_s`` and ``train_cpu_s`` are the
        run's divided by the number of seeds, ``cpu_pct`` the run's; every result's
        ``batched_policy`` is the stacked deterministic policy (group-major
        ``"observation"`` ``[S*E, d]`` -> ``"action"``).
    """
    cfg = to_object(cfg)
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise ValueError(f"seeds={seeds} must be distinct non-negative integers (at least one)")
    for name, value in (("job_dirs", job_dirs), ("trackers", trackers)):
        if value is not None and len(value) != len(seeds):
            raise ValueError(f"{name} has {len(value)} entries, seeds={seeds} needs {len(seeds)}")
    for d in job_dirs:
        Path(d).mkdir(parents=True, exist_ok=True)
    entry = _trained_entry(cfg)
    if make_env is None:
        make_env = lambda: make_train_env(cfg, seeds=seeds)  # noqa: E731
    return train_loop(cfg, entry.impl, SeedSet(seeds, job_dirs, make_env, trackers, set_dir))


def load_policy(path: Path, cfg: Config) -> tuple[torch.nn.Module, dict]:
    """``(deterministic actor, norm_state)`` from ``policy.pt`` (``weights_only=True``).

    Args:
        path: the ``policy.pt`` written by :func:`train`.
        cfg: the run's config; the stored algorithm and controller must match it.
    """
    return _load_policy(Path(path), cfg)
