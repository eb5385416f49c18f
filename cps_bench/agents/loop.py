"""The training loop of every algorithm: collect → update → log → checkpoint → resume → policy.

In the spirit of BenchMARL's ``Experiment``: the loop owns the collector, the counters,
the curves, the checkpoints and the final ``policy.pt``; an :class:`Algorithm` (PPO, DDPG)
owns its models, loss modules, optimisers and whatever else it must carry between batches
(DDPG: replay buffer, target networks, exploration noise), and says how one collected
batch updates them.

Checkpoints (``job_dir/checkpoint.pt``, at the end and at the iterations that are multiples
of ``train.checkpoint_every`` once ``train.checkpoint_interval_s`` seconds have passed since
the last one or the start: :class:`CheckpointClock`; the one before is kept as
``checkpoint.prev.pt``) hold everything the next
iteration depends on, so a run resumed with ``train.resume=true`` continues the very same
stream and ends bit-identical to the uninterrupted run:

* the algorithm's state (:meth:`Algorithm.state_dict`);
* the environment's state (``env.state_dict()``: every component's per-episode state, the
  observation-norm statistics and the env's random generator, :mod:`cps_bench.envs.state`);
* the collector's carried tensordict (the observation the next step starts from, with the
  episode return so far and the noise state the policy keeps there) and its trajectory
  counter;
* the global RNGs (python, numpy, torch), the counters, the curves and the episode
  statistics accumulated since the last logged point;
* the training time and CPU seconds spent up to it (``"spent"``, over every segment of a
  resumed run), so a resumed run's ``train_time_s`` and ``train_cpu_s`` count the segments
  before a kill too (not part of what the next iteration depends on).

A resumed run prints the frame it continues from.

A checkpoint of another format (written by an older version) stops the run with one line
(:class:`~cps_bench.agents.common.CheckpointError`).
"""

from __future__ import annotations

import dataclasses
import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import psutil
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector

from cps_bench.agents.common import (
    CheckpointError,
    Curves,
    EpisodeStats,
    Progress,
    Rate,
    TrainResult,
    atomic_save,
    load_checkpoint,
    save_policy,
)
from cps_bench.agents.stacked import STACKED, build_single, group_norm_states
from cps_bench.controllers.base import controller_of
from cps_bench.envs.draws import seed_everything
from cps_bench.records.monitor import CPUMonitor

if TYPE_CHECKING:
    from cps_bench.config.schema import Config

CHECKPOINT = "checkpoint.pt"
CHECKPOINT_FORMAT = 2  # 1: no env / collector / RNG state (resume was not bit-identical)


class Algorithm:
    """The algorithm-specific part of a training run; subclasses read top to bottom.

    The constructor builds everything from the training env (it may append transforms
    to it first, e.g. DDPG's ``InitTracker``) and sets :attr:`policy`, the collection
    policy. The loop then calls :meth:`update` once per collected batch.

    Args:
        cfg: validated config (``cfg.algo`` is the algorithm's schema).
        env: the training env.
    """

    name: ClassVar[str]
    activation: ClassVar[str]  # of the actor's MLP, stored in policy.pt
    policy: nn.Module  # what the collector runs

    def __init__(self, cfg: Config, env):
        self.cfg = cfg
        self.algo = cfg.algo
        self.env = env
        self.wrapper = controller_of(env)

    def update(self, data: TensorDictBase, *, iteration: int, frames: int) -> dict:
        """Learn from one collected batch; return the losses to log (``name -> tensor``)."""
        raise NotImplementedError

    def ready_to_log(self, stats: EpisodeStats) -> bool:
        """Whether this iteration adds a point to the curves (default: every iteration)."""
        return True

    def metrics(self) -> dict[str, float]:
        """Algorithm-specific values logged with each point (learning rate, noise level)."""
        return {}

    def state_dict(self) -> dict[str, Any]:
        """Everything of the algorithm the next iteration depends on (checkpoints)."""
        raise NotImplementedError

    def load_state_dict(self, state: dict[str, Any]) -> None:
        raise NotImplementedError

    def deterministic_policy(self) -> TensorDictModule:
        """The evaluated policy (:func:`~cps_bench.agents.common.deterministic_policy`)."""
        raise NotImplementedError


@dataclass
class LoopState:
    """Counters, curves and statistics of a run (restored from a checkpoint on resume)."""

    curves: Curves
    iteration: int = 0
    frames: int = 0
    stats: EpisodeStats = field(default_factory=EpisodeStats)
    rate: Rate = field(default_factory=Rate)  # wall clock: not part of the checkpoint

    @classmethod
    def restore(cls, ckpt: dict | None, tracker) -> LoopState:
        if ckpt is None:
            return cls(Curves(tracker))
        state = cls(Curves(tracker, ckpt["curves"]), ckpt["iteration"], ckpt["frames"])
        state.stats.load_state_dict(ckpt["stats"])
        return state


class Spent:
    """Training time and CPU seconds over the segments of a run: those before the checkpoint
    resumed from (``ckpt["spent"]``) plus this process's since :meth:`start`."""

    def __init__(self, ckpt: dict | None):
        prior = (ckpt or {}).get("spent") or {}
        self.prior_s = float(prior.get("train_time_s", 0.0))
        self.prior_cpu_s = float(prior.get("train_cpu_s", 0.0))
        self.start()

    def start(self) -> None:
        self.t0, self.cpu0 = time.perf_counter(), _process_cpu_s()

    def now(self) -> dict[str, float]:
        """``{"train_time_s", "train_cpu_s"}`` up to now: what a checkpoint stores."""
        return {
            "train_time_s": self.prior_s + time.perf_counter() - self.t0,
            "train_cpu_s": self.prior_cpu_s + _process_cpu_s() - self.cpu0,
        }


def _process_cpu_s() -> float:
    t = psutil.Process().cpu_times()
    return t.user + t.system


def say_resumed(path: Path, frames: int, total: int, iteration: int) -> None:
    """The line of a resumed run: which checkpoint, from which frame."""
    print(
        f"[cps_bench] resuming from {path} at frame {frames} of {total} (iteration {iteration})",
        flush=True,
    )


# --------------------------------------------------------------------------- RNGs, collector


def rng_state() -> dict:
    """The global python, numpy and torch RNG states as tensors (``weights_only`` loads them)."""
    version, words, gauss = random.getstate()
    _, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "python": torch.tensor(words, dtype=torch.int64),
        "python_meta": [version, gauss],
        "numpy": torch.from_numpy(keys.astype(np.int64)),
        "numpy_meta": [int(pos), int(has_gauss), float(cached)],
    }


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    version, gauss = state["python_meta"]
    random.setstate((version, tuple(int(w) for w in state["python"].tolist()), gauss))
    pos, has_gauss, cached = state["numpy_meta"]
    keys = state["numpy"].numpy().astype(np.uint32)
    np.random.set_state(("MT19937", keys, pos, has_gauss, cached))


def make_collector(env, policy, frames_per_batch: int, frames: int) -> Collector:
    """A single-process collector of ``frames`` frames in batches of ``frames_per_batch``."""
    return Collector(
        env,
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=frames,
        trust_policy=True,
        auto_register_policy_transforms=False,
    )


def collector_state(collector: Collector) -> dict:
    """The carried tensordict (flat keys) and the trajectory counter of ``collector``."""
    carrier = collector._carrier.flatten_keys("/")
    out = {"carrier": {k: v.clone() for k, v in carrier.items()}}
    if collector.track_traj_ids:
        out["traj_pool"] = collector._traj_pool.state_dict()
    return out


def load_collector_state(collector: Collector, state: dict) -> None:
    """Replace the carrier ``collector`` made with its own reset by the checkpoint's."""
    old = collector._carrier
    carrier = TensorDict(state["carrier"], batch_size=old.batch_size, device=old.device)
    collector._carrier = carrier.unflatten_keys("/")
    if collector.track_traj_ids:
        collector._traj_pool.load_state_dict(state["traj_pool"])


# --------------------------------------------------------------------------- checkpoints


def check_format(ckpt: dict, path: Path) -> None:
    """A checkpoint written by another version stops the run with one line."""
    got = ckpt.get("format", 1)
    if got != CHECKPOINT_FORMAT:
        raise CheckpointError(
            path,
            f"checkpoint format {got}, this version resumes format {CHECKPOINT_FORMAT} only; "
            "delete it or run with train.resume=false",
        )


class CheckpointClock:
    """When the loop writes a checkpoint: at an iteration that is a multiple of ``every``,
    once ``interval_s`` seconds (wall clock) have passed since the last one (or since the
    loop started); ``interval_s <= 0``: at every such iteration.

    A checkpoint costs the same whatever the iteration does: DDPG's holds the replay buffer
    (123 MB for a seed set of the paper study) and its iterations are short (320 frames a
    seed), so ``every`` alone would write it every few seconds. The interval bounds that
    cost; a crash loses at most about ``interval_s`` seconds of training. Where checkpoints
    fall does not change the run: a resumed run continues the same stream from any of them.
    """

    def __init__(self, every: int, interval_s: float):
        self.every, self.interval_s = every, interval_s
        self.last = time.perf_counter()

    def due(self, iteration: int) -> bool:
        if iteration % self.every:
            return False
        now = time.perf_counter()
        if self.interval_s > 0 and now - self.last < self.interval_s:
            return False
        self.last = now
        return True


def save_checkpoint(
    path: Path, algo: Algorithm, state: LoopState, env, collector, spent: Spent | None = None
) -> None:
    """Write the checkpoint of the run as it is now (see the module docstring)."""
    ckpt = {
        "spent": spent.now() if spent is not None else {},
        "format": CHECKPOINT_FORMAT,
        "algo": algo.name,
        "iteration": state.iteration,
        "frames": state.frames,
        "curves": state.curves.as_dict(),
        "stats": state.stats.state_dict(),
        "rng": rng_state(),
        "env": env.state_dict(),
        "collector": collector_state(collector) if collector is not None else None,
        "algo_state": algo.state_dict(),
    }
    atomic_save(ckpt, path, keep_previous=True)


def resume(ckpt: dict, algo: Algorithm, env, collector) -> None:
    """Put the algorithm, the env, the collector and the RNGs back where the checkpoint was.

    Called after the collector is built: its own reset (and the models' initialisation)
    consumed random numbers and changed the env, which this undoes.
    """
    algo.load_state_dict(ckpt["algo_state"])
    env.load_state_dict(ckpt["env"])
    if collector is not None:
        load_collector_state(collector, ckpt["collector"])
    set_rng_state(ckpt["rng"])


# --------------------------------------------------------------------------- the loop


def train_loop(
    cfg: Config, algorithm: type[Algorithm], *, job_dir: Path, make_env, tracker=None
) -> TrainResult:
    """Train ``cfg.controller`` with ``algorithm``; write ``policy.pt`` and ``checkpoint.pt``.

    Args:
        cfg: validated config.
        algorithm: the registered :class:`Algorithm` subclass of ``cfg.algo``.
        job_dir: output folder.
        make_env: ``make_env()`` builds the training env.
        tracker: optional :class:`cps_bench.records.tracking.Tracker` for the ``train/*`` curves
            (logged at each checkpoint and at the end).
    """
    job_dir = Path(job_dir)
    path = job_dir / CHECKPOINT
    ckpt = load_checkpoint(path, cfg)
    if ckpt is not None:
        check_format(ckpt, path)
    seed_everything(cfg.seed)
    env = make_env()
    algo = algorithm(cfg, env)
    state = LoopState.restore(ckpt, tracker)
    remaining = cfg.train.total_frames - state.frames  # <= 0: a finished run was resumed
    collector = None
    if remaining > 0:
        collector = make_collector(env, algo.policy, cfg.algo.frames_per_batch, remaining)
    if ckpt is not None:
        resume(ckpt, algo, env, collector)
        say_resumed(path, state.frames, cfg.train.total_frames, state.iteration)
    bar = Progress(cfg, initial=state.frames, desc=f"{algo.name}/{cfg.controller.name}")
    state.rate = Rate()
    spent = Spent(ckpt)
    clock = CheckpointClock(cfg.train.checkpoint_every, cfg.train.checkpoint_interval_s)
    try:
        with CPUMonitor() as mon:
            for data in collector if collector is not None else ():
                iterate(algo, state, data, bar)
                if clock.due(state.iteration):
                    save_checkpoint(path, algo, state, env, collector, spent)
                    state.curves.flush()
        train_time = spent.now()["train_time_s"]
        if collector is not None or ckpt is None:  # (a finished run resumed keeps its own)
            save_checkpoint(path, algo, state, env, collector, spent)
    finally:
        if collector is not None:
            collector.shutdown()
        bar.close()
    state.curves.flush()
    result = finish(cfg, algo, state, job_dir, train_time, mon.mean_pct)
    if ckpt is not None:
        result.resumed_from, result.prior_cpu_s = int(ckpt["frames"]), spent.prior_cpu_s
    return result


def iterate(algo: Algorithm, state: LoopState, data: TensorDictBase, bar) -> None:
    """One iteration on a collected batch: statistics, the update, a point of the curves."""
    n = data.numel()
    state.frames += n
    state.stats.add_batch(data)
    state.rate.add(n)
    losses = algo.update(data, iteration=state.iteration, frames=state.frames)
    if losses:
        state.stats.add_losses(losses)
    state.iteration += 1
    ret = None
    if algo.ready_to_log(state.stats):
        metrics = state.stats.pop()
        metrics.update(frames_per_s=state.rate.tick(), **algo.metrics())
        state.curves.add(state.frames, metrics)
        ret = state.curves.last("episode_return")
    bar.update(n, ret)


def finish(cfg, algo: Algorithm, state: LoopState, job_dir: Path, train_time, cpu_pct):
    """The deterministic policy, ``policy.pt`` and the :class:`TrainResult`."""
    policy = algo.deterministic_policy()
    norm_state = {k: v.clone() for k, v in algo.wrapper.norm.state_dict().items()}
    policy_path = job_dir / "policy.pt"
    save_policy(
        policy_path,
        policy,
        cfg=cfg,
        norm_state=norm_state,
        hidden=cfg.algo.hidden,
        activation=algo.activation,
    )
    curves = state.curves.as_dict()
    return TrainResult(policy, norm_state, state.frames, train_time, cpu_pct, curves, policy_path)


# --------------------------------------------------------------------------- seed sets

SEEDSET_DIR = "seedset"  # next to the job dirs: the set's checkpoint


@dataclass
class SeedSet:
    """What :func:`train_seed_set` needs beside the config.

    Args:
        seeds: the seeds, in the grouped env's group order.
        job_dirs: one output folder per seed (``policy.pt`` of seed ``k`` in ``job_dirs[k]``).
        make_env: ``make_env()`` builds the grouped training env (``S * train.num_envs``
            episodes, group ``k`` drawing what seed ``seeds[k]``'s own env draws).
        make_seed_env: ``make_seed_env(cfg_k)`` builds the single-seed training env of
            ``cfg_k`` (seed ``k``'s learner is built on it, as its own run builds it).
        trackers: one tracker (or None) per seed for its ``train/*`` curves.
        set_dir: the set's checkpoint folder; default ``job_dirs[0].parent / "seedset"``.
    """

    seeds: list[int]
    job_dirs: list[Path]
    make_env: Any
    make_seed_env: Any
    trackers: list | None = None
    set_dir: Path | None = None

    def __post_init__(self) -> None:
        self.seeds = [int(s) for s in self.seeds]
        self.job_dirs = [Path(d) for d in self.job_dirs]
        self.trackers = list(self.trackers) if self.trackers else [None] * len(self.seeds)
        if self.set_dir is None:
            self.set_dir = self.job_dirs[0].parent / SEEDSET_DIR
        self.set_dir = Path(self.set_dir)


def train_seed_set(cfg: Config, algorithm: type[Algorithm], run: SeedSet) -> list[TrainResult]:
    """Train the seeds ``run.seeds`` of ``cfg`` as one stacked learner on the grouped env.

    The loop of :func:`train_loop` for a set: one collector over the grouped env with the
    stacked collection policy, one update of every seed per batch, per-seed statistics and
    curves (the batch split by group), one checkpoint of the whole set
    (``run.set_dir / "checkpoint.pt"``, when :class:`CheckpointClock` says and at the end;
    ``train.resume=true`` continues from it), and per seed a ``policy.pt`` in the
    single-seed format with its group's norm state.

    Returns:
        One :class:`TrainResult` per seed; see :func:`finish_set` for the shared costs.
    """
    S, path = len(run.seeds), run.set_dir / CHECKPOINT
    ckpt = load_checkpoint(path, cfg)
    if ckpt is not None:
        check_format(ckpt, path)
        if ckpt.get("seeds") != run.seeds:
            raise CheckpointError(path, f"it holds seeds {ckpt.get('seeds')}, not {run.seeds}")
    singles = [build_single(cfg, s, algorithm, run.make_seed_env) for s in run.seeds]
    env = run.make_env()
    algo = STACKED[algorithm.name](cfg, env, singles)
    del singles
    loops = [LoopState.restore(ckpt and ckpt["loops"][k], t) for k, t in enumerate(run.trackers)]
    remaining = cfg.train.total_frames - loops[0].frames
    collector = None
    if remaining > 0:
        fpb = cfg.algo.frames_per_batch
        collector = make_collector(env, algo.policy, S * fpb, S * remaining)
    if ckpt is not None:
        resume(ckpt, algo, env, collector)
        say_resumed(path, loops[0].frames, cfg.train.total_frames, loops[0].iteration)
    desc = f"{algo.name}/{cfg.controller.name} x{S} seeds"
    bar = Progress(cfg, initial=loops[0].frames, desc=desc)
    for st in loops:
        st.rate = Rate()
    spent = Spent(ckpt)
    clock = CheckpointClock(cfg.train.checkpoint_every, cfg.train.checkpoint_interval_s)
    try:
        with CPUMonitor() as mon:
            for data in collector if collector is not None else ():
                iterate_set(algo, loops, data, bar)
                if clock.due(loops[0].iteration):
                    save_set_checkpoint(path, run.seeds, algo, loops, env, collector, spent)
                    for st in loops:
                        st.curves.flush()
        train_time = spent.now()["train_time_s"]
        if collector is not None or ckpt is None:
            save_set_checkpoint(path, run.seeds, algo, loops, env, collector, spent)
    finally:
        if collector is not None:
            collector.shutdown()
        bar.close()
    for st in loops:
        st.curves.flush()
    results = finish_set(cfg, algo, loops, run, train_time, mon, spent.prior_cpu_s)
    for r in results if ckpt is not None else ():
        r.resumed_from = int(ckpt["loops"][0]["frames"])
    return results


def iterate_set(algo, loops: list[LoopState], data: TensorDictBase, bar) -> None:
    """One iteration of a set: per-seed statistics (group ``k`` = seed ``k``), the update of
    every seed, a point of each seed's curves."""
    S = len(loops)
    n = data.numel() // S
    per_seed = data.reshape(S, data.shape[0] // S, *data.shape[1:])
    for k, st in enumerate(loops):
        st.frames += n
        st.stats.add_batch(per_seed[k])
        st.rate.add(n)
    losses = algo.update(data, iteration=loops[0].iteration, frames=loops[0].frames)
    for st, loss in zip(loops, losses):
        if loss:
            st.stats.add_losses(loss)
        st.iteration += 1
    ret = None
    if algo.ready_to_log([st.stats for st in loops]):
        shared = algo.metrics()
        for st in loops:
            metrics = st.stats.pop()
            metrics.update(frames_per_s=st.rate.tick(), **shared)
            st.curves.add(st.frames, metrics)
        ret = loops[0].curves.last("episode_return")
    bar.update(n, ret)


def save_set_checkpoint(
    path: Path, seeds, algo, loops: list[LoopState], env, collector, spent: Spent | None = None
) -> None:
    """The set's checkpoint: as :func:`save_checkpoint`, with every seed's counters, curves
    and statistics (``"loops"``) and the seeds; ``"spent"`` is the set's."""
    ckpt = {
        "spent": spent.now() if spent is not None else {},
        "format": CHECKPOINT_FORMAT,
        "algo": algo.name,
        "seeds": list(seeds),
        "loops": [
            {
                "iteration": st.iteration,
                "frames": st.frames,
                "curves": st.curves.as_dict(),
                "stats": st.stats.state_dict(),
            }
            for st in loops
        ],
        "rng": rng_state(),
        "env": env.state_dict(),
        "collector": collector_state(collector) if collector is not None else None,
        "algo_state": algo.state_dict(),
    }
    atomic_save(ckpt, path, keep_previous=True)


def finish_set(cfg, algo, loops: list[LoopState], run: SeedSet, train_time, mon, prior_cpu_s=0.0):
    """Per seed: its deterministic actor, ``policy.pt`` and :class:`TrainResult`.

    ``train_time_s`` and ``train_cpu_s`` are the set's divided by S (each seed's share of
    the one process; ``prior_cpu_s``: the set's CPU seconds before the checkpoint resumed
    from); ``cpu_pct`` is the set's (a utilisation, the same for every share).
    ``batched_policy`` (the same module on every result) is the stacked deterministic
    policy: it reads a group-major ``"observation"`` ``[S*E, d]`` and writes ``"action"``.
    """
    S = len(run.seeds)
    batched = algo.deterministic_policy()
    norms = group_norm_states(algo.wrapper, S)
    out = []
    for k, seed in enumerate(run.seeds):
        policy = algo.seed_policy(k)
        path = run.job_dirs[k] / "policy.pt"
        cfg_k = dataclasses.replace(cfg, seed=seed)
        save_policy(
            path, policy, cfg=cfg_k, norm_state=norms[k], hidden=cfg.algo.hidden,
            activation=algo.activation,
        )  # fmt: skip
        res = TrainResult(
            policy, norms[k], loops[k].frames, train_time / S, mon.mean_pct,
            loops[k].curves.as_dict(), path, train_cpu_s=(mon.cpu_s + prior_cpu_s) / S,
            batched_policy=batched,
        )  # fmt: skip
        out.append(res)
    return out
