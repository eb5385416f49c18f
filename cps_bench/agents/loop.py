"""The training loop of every algorithm: collect → update → log → checkpoint → resume → policy.

One loop for S seeds of one configuration; a single seed is a set of one (``S = 1``). In
the spirit of BenchMARL's ``Experiment``: the loop owns the collector, the counters, the
curves, the checkpoints and each seed's ``policy.pt``; an :class:`Algorithm` (PPO, DDPG)
owns its models, loss, optimisers and whatever else it must carry between batches (DDPG:
replay buffer, target networks, exploration noise), and says how one collected batch
updates every seed. The env holds ``S * train.num_envs`` episodes, group ``k`` (rows
``k * num_envs .. (k + 1) * num_envs - 1``) seed ``k``'s: its statistics, curves and
``policy.pt`` are its own (:mod:`cps_bench.agents.stacked`).

Checkpoints (``checkpoint.pt`` in the run's folder, at the end and at the iterations that
are multiples of ``train.checkpoint_every`` once ``train.checkpoint_interval_s`` seconds
have passed since the last one or the start: :class:`CheckpointClock`; the one before is
kept as ``checkpoint.prev.pt``) hold everything the next iteration depends on, so a run
resumed with ``train.resume=true`` continues the very same stream and ends bit-identical to
the uninterrupted run:

* the seeds and the algorithm's state (:meth:`Algorithm.state_dict`: every seed's
  parameters, optimiser moments and random generator);
* the environment's state (``env.state_dict()``: every component's per-episode state, the
  observation-norm statistics and the env's random generator, :mod:`cps_bench.envs.state`);
* the collector's carried tensordict (the observation the next step starts from, with the
  episode return so far and the noise state the policy keeps there) and its trajectory
  counter;
* the global RNGs (python, numpy, torch), and per seed (``"loops"``) the counters, the
  curves and the episode statistics accumulated since the last logged point;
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
    deterministic_policy,
    load_checkpoint,
    make_mlp,
    save_policy,
)
from cps_bench.agents.stacked import (
    action_bounds,
    group_norm_states,
    stacked_policy,
    unstack_mlp,
)
from cps_bench.controllers.base import controller_of
from cps_bench.records.monitor import CPUMonitor

if TYPE_CHECKING:
    from cps_bench.config.schema import Config

CHECKPOINT = "checkpoint.pt"
# 1: no env / collector / RNG state (resume was not bit-identical); 2: a single seed's run
# kept the state of a learner of its own (the seed sets' state was that of format 3)
CHECKPOINT_FORMAT = 3


class Algorithm:
    """The algorithm-specific part of a training run of the seeds ``seeds``; subclasses read
    top to bottom.

    The constructor builds everything from the training env (it may append transforms to
    it first, e.g. DDPG's ``InitTracker``): each seed's networks as that seed's run builds
    them, stacked ``[S, ...]`` (:func:`~cps_bench.agents.stacked.build_seeds`), and
    :attr:`policy`, the collection policy of every seed on the group-major batch. The loop
    then calls :meth:`update` once per collected batch.

    Args:
        cfg: validated config (``cfg.algo`` is the algorithm's schema; its ``seed`` is not
            used, the seeds are ``seeds``).
        env: the training env (``len(seeds) * train.num_envs`` episodes, group ``k`` seed
            ``seeds[k]``'s).
        seeds: the seeds, in the env's group order.
    """

    name: ClassVar[str]
    activation: ClassVar[str]  # of the actor's MLP, stored in policy.pt
    policy: nn.Module  # what the collector runs

    def __init__(self, cfg: Config, env, seeds: list[int]):
        self.cfg, self.algo, self.env = cfg, cfg.algo, env
        self.wrapper = controller_of(env)
        self.seeds = [int(s) for s in seeds]
        self.S = len(self.seeds)
        self.low, self.high = action_bounds(env)

    def update(self, data: TensorDictBase, *, iteration: int, frames: int) -> list[dict]:
        """Learn from one collected batch; return each seed's losses to log (``name -> tensor``)."""
        raise NotImplementedError

    def ready_to_log(self, stats: list[EpisodeStats]) -> bool:
        """Whether this iteration adds a point to the curves (default: every iteration)."""
        return True

    def metrics(self) -> dict[str, float]:
        """Algorithm-specific values logged with each point (learning rate, noise level)."""
        return {}

    def actor_params(self) -> list[torch.Tensor]:
        """The stacked parameters of the actor's MLP (the deterministic policy's)."""
        raise NotImplementedError

    def state_dict(self) -> dict[str, Any]:
        """Everything of the algorithm the next iteration depends on (checkpoints)."""
        raise NotImplementedError

    def load_state_dict(self, state: dict[str, Any]) -> None:
        raise NotImplementedError

    def deterministic_policy(self) -> TensorDictModule:
        """The S deterministic actors on a group-major ``"observation"`` ``[S*E, d]``."""
        act = {"tanh": torch.tanh, "relu": torch.relu}[self.activation]
        return stacked_policy(self.actor_params(), act, self.low, self.high)

    def seed_policy(self, k: int) -> TensorDictModule:
        """Seed ``k``'s deterministic actor, a ``BoundedMLP`` module (what ``policy.pt`` stores)."""
        p = self.actor_params()
        hidden = [int(w.shape[1]) for w in p[0:-2:2]]
        mlp = make_mlp(int(p[0].shape[2]), int(p[-2].shape[1]), hidden, self.activation)
        return deterministic_policy(unstack_mlp(p, k, mlp), self.low, self.high).eval()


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
    path: Path, seeds, algo: Algorithm, loops: list[LoopState], env, collector,
    spent: Spent | None = None,
) -> None:  # fmt: skip
    """Write the checkpoint of the run as it is now (see the module docstring): every seed's
    counters, curves and statistics (``"loops"``) and the seeds; ``"spent"`` is the run's."""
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


def read_checkpoint(path: Path, cfg: Config, seeds: list[int], *, warn: bool = True):
    """The checkpoint a run of ``seeds`` resumes from (``train.resume=true``), or None; one
    of another format or of other seeds stops the run with one line."""
    ckpt = load_checkpoint(path, cfg, warn=warn)
    if ckpt is not None:
        check_format(ckpt, path)
        if ckpt.get("seeds") != list(seeds):
            raise CheckpointError(path, f"it holds seeds {ckpt.get('seeds')}, not {list(seeds)}")
    return ckpt


# --------------------------------------------------------------------------- the loop

SEEDSET_DIR = "seedset"  # next to the job dirs of a set of several seeds: its checkpoint


@dataclass
class SeedSet:
    """What :func:`train_loop` needs beside the config and the algorithm.

    Args:
        seeds: the seeds, in the training env's group order (one seed: a single run).
        job_dirs: one output folder per seed (``policy.pt`` of seed ``k`` in ``job_dirs[k]``).
        make_env: ``make_env()`` builds the training env (``S * train.num_envs`` episodes,
            group ``k`` drawing what the training env of seed ``seeds[k]`` alone draws).
        trackers: one tracker (or None) per seed for its ``train/*`` curves.
        set_dir: the run's checkpoint folder; default ``job_dirs[0]`` for one seed,
            ``job_dirs[0].parent / "seedset"`` for several.
    """

    seeds: list[int]
    job_dirs: list[Path]
    make_env: Any
    trackers: list | None = None
    set_dir: Path | None = None

    def __post_init__(self) -> None:
        self.seeds = [int(s) for s in self.seeds]
        self.job_dirs = [Path(d) for d in self.job_dirs]
        self.trackers = list(self.trackers) if self.trackers else [None] * len(self.seeds)
        if self.set_dir is None:
            one = len(self.seeds) == 1
            self.set_dir = self.job_dirs[0] if one else self.job_dirs[0].parent / SEEDSET_DIR
        self.set_dir = Path(self.set_dir)


def train_loop(cfg: Config, algorithm: type[Algorithm], run: SeedSet) -> list[TrainResult]:
    """Train the seeds ``run.seeds`` of ``cfg`` with ``algorithm``; write each seed's
    ``policy.pt`` and the run's ``checkpoint.pt``.

    One collector over the training env with the algorithm's collection policy, one update
    of every seed per batch, per-seed statistics and curves (the batch split by group), one
    checkpoint of the whole run (``run.set_dir / "checkpoint.pt"``, when
    :class:`CheckpointClock` says and at the end; ``train.resume=true`` continues from it),
    and per seed a ``policy.pt`` with its group's norm state.

    Returns:
        One :class:`TrainResult` per seed; see :func:`finish` for the shared costs.
    """
    S, path = len(run.seeds), run.set_dir / CHECKPOINT
    ckpt = read_checkpoint(path, cfg, run.seeds)
    env = run.make_env()
    algo = algorithm(cfg, env, run.seeds)
    loops = [LoopState.restore(ckpt and ckpt["loops"][k], t) for k, t in enumerate(run.trackers)]
    remaining = cfg.train.total_frames - loops[0].frames  # <= 0: a finished run was resumed
    collector = None
    if remaining > 0:
        fpb = cfg.algo.frames_per_batch
        collector = make_collector(env, algo.policy, S * fpb, S * remaining)
    if ckpt is not None:
        resume(ckpt, algo, env, collector)
        say_resumed(path, loops[0].frames, cfg.train.total_frames, loops[0].iteration)
    desc = f"{algo.name}/{cfg.controller.name}" + (f" x{S} seeds" if S > 1 else "")
    bar = Progress(cfg, initial=loops[0].frames, desc=desc)
    for st in loops:
        st.rate = Rate()
    spent = Spent(ckpt)
    clock = CheckpointClock(cfg.train.checkpoint_every, cfg.train.checkpoint_interval_s)
    try:
        with CPUMonitor() as mon:
            for data in collector if collector is not None else ():
                iterate(algo, loops, data, bar)
                if clock.due(loops[0].iteration):
                    save_checkpoint(path, run.seeds, algo, loops, env, collector, spent)
                    for st in loops:
                        st.curves.flush()
        train_time = spent.now()["train_time_s"]
        if collector is not None or ckpt is None:  # (a finished run resumed keeps its own)
            save_checkpoint(path, run.seeds, algo, loops, env, collector, spent)
    finally:
        if collector is not None:
            collector.shutdown()
        bar.close()
    for st in loops:
        st.curves.flush()
    results = finish(cfg, algo, loops, run, train_time, mon, spent.prior_cpu_s)
    for r in results if ckpt is not None else ():
        r.resumed_from = int(ckpt["loops"][0]["frames"])
    return results


def iterate(algo: Algorithm, loops: list[LoopState], data: TensorDictBase, bar) -> None:
    """One iteration on a collected batch: per-seed statistics (group ``k`` = seed ``k``),
    the update of every seed, a point of each seed's curves."""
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


def finish(cfg, algo: Algorithm, loops: list[LoopState], run: SeedSet, train_time, mon,
           prior_cpu_s: float = 0.0) -> list[TrainResult]:  # fmt: skip
    """Per seed: its deterministic actor, ``policy.pt`` and :class:`TrainResult`.

    ``train_time_s`` and ``train_cpu_s`` are the run's divided by S (each seed's share of
    the one process; ``prior_cpu_s``: the run's CPU seconds before the checkpoint resumed
    from, of which each result's ``prior_cpu_s`` is the share); ``cpu_pct`` is the run's (a
    utilisation, the same for every share). ``batched_policy`` (the same module on every
    result) is the stacked deterministic policy: it reads a group-major ``"observation"``
    ``[S*E, d]`` and writes ``"action"``.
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
            batched_policy=batched, prior_cpu_s=prior_cpu_s / S,
        )  # fmt: skip
        out.append(res)
    return out
