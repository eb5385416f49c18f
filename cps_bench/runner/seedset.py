"""Seed sets: the seeds of one configuration in one job (``seeds=[0,1,2,3,4]``).

A seed set trains and evaluates its seeds in one process: one training env of
``len(seeds) × train.num_envs`` episodes and one evaluation env per group of scenarios
(:func:`cps_bench.evaluation.evaluate.scenario_batches`), each seed a group of episodes that draws
exactly what the single-seed run of that seed draws (docs/model.md, Seed sets). What a set writes is what the single-seed jobs of its seeds write, one per seed:

* ``<job dir>/seed_<k>/`` is the job directory of seed ``k``: ``.hydra/config.yaml`` and
  ``overrides.yaml`` (``seed=<k>``, no ``seeds``), ``job.json``, ``eval/``, ``plots/``,
  ``policy.pt``, ``train/``, ``timing.json``; the report, ``cps_bench.runner.sync`` and
  ``cps_bench.evaluation.evaluate`` read it as they read a single-seed job's;
* one MLflow run per seed, with the params, tags and config hash of the single-seed job
  (``seed=<k>``), so the runs of a set and of single-seed jobs compare in one table;
* ``<job dir>/job.json`` is the set's state: ``members`` lists the seed directories.

Times are shared: a seed's ``train_time_s``, ``train_cpu_s``, ``eval_time_s`` and
``wall_time_s`` are the set's divided by the number of seeds it ran (``timing.json`` keeps
the set's own as ``set_*``). A set that is run again in the same sweep skips the seeds that
finished and runs the others as a smaller set.
"""

from __future__ import annotations

import contextlib
import copy
import json
import time
from dataclasses import dataclass
from pathlib import Path

from omegaconf import DictConfig, ListConfig, OmegaConf, open_dict

from cps_bench.config.schema import Config, to_object
from cps_bench.envs.draws import seed_everything
from cps_bench.records import atomic, jobs

MEMBER_DIR = "seed_{}"


@dataclass
class Member:
    """One seed of a set: its config (``seed=<k>``, ``seeds=null``) and job directory."""

    seed: int
    dcfg: DictConfig
    cfg: Config
    job_dir: Path
    name: str
    chash: str


def member_config(dcfg: DictConfig, seed: int) -> DictConfig:
    """The config of seed ``seed`` of a set: the single-seed job's (``seed=<k>``, no set)."""
    out = copy.deepcopy(dcfg)
    with open_dict(out):
        out.seed = int(seed)
        out.seeds = None
    return out


def member_overrides(overrides: list[str], seed: int) -> list[str]:
    """A set's Hydra overrides as the single-seed job of ``seed`` would have them."""
    keep = [o for o in overrides if o.split("=", 1)[0].lstrip("+~") not in ("seed", "seeds")]
    return [*keep, f"seed={int(seed)}"]


def members_of(dcfg: DictConfig, job_dir: Path) -> list[Member]:
    """The members of the set ``dcfg`` (its ``seeds`` in order) under ``job_dir``."""
    from cps_bench.runner.job_steps import run_name

    out = []
    for seed in dcfg.seeds:
        m = member_config(dcfg, int(seed))
        cfg = to_object(m)
        d = job_dir / MEMBER_DIR.format(int(seed))
        out.append(Member(int(seed), m, cfg, d, run_name(cfg), jobs.config_hash(m)))
    return out


def write_member_hydra(set_dir: Path, member: Member) -> None:
    """``<member>/.hydra/``: the config and overrides of the single-seed job of its seed."""
    src, dst = set_dir / ".hydra", member.job_dir / ".hydra"
    atomic.write_text(dst / "config.yaml", OmegaConf.to_yaml(member.dcfg))
    overrides: list[str] = []
    if (src / "overrides.yaml").is_file():
        loaded = OmegaConf.load(src / "overrides.yaml")
        overrides = [str(o) for o in loaded] if isinstance(loaded, ListConfig) else []
    text = OmegaConf.to_yaml(OmegaConf.create(member_overrides(overrides, member.seed)))
    atomic.write_text(dst / "overrides.yaml", text)
    if (src / "hydra.yaml").is_file():
        atomic.write_bytes(dst / "hydra.yaml", (src / "hydra.yaml").read_bytes())


def is_set(dcfg: DictConfig) -> bool:
    """Whether ``dcfg`` is a seed set (``seeds`` given)."""
    return dcfg.get("seeds", None) is not None


# --------------------------------------------------------------------------- phases


def train_members(members: list[Member], trackers: list, set_dir: Path) -> list:
    """Train the members together (:func:`cps_bench.agents.training.train_seeds`; nothing for
    ``algo=none``); log each seed's policy and curves into its run. One
    :class:`~cps_bench.runner.job_steps.Trained` per member, ``batched_policy`` the set's policy.
    """
    from cps_bench.agents.training import train_seeds
    from cps_bench.records.monitor import CPUMonitor
    from cps_bench.runner.job_steps import Trained, say, write_curves

    cfg = members[0].cfg
    if cfg.algo.name == "none":
        return [Trained() for _ in members]
    seeds = [m.seed for m in members]
    say(f"[cps_bench] training {cfg.algo.name} for {cfg.train.total_frames} frames, seeds {seeds}")
    with CPUMonitor(interval=1.0) as mon:
        results = train_seeds(cfg, seeds, [m.job_dir for m in members], trackers,
                              set_dir=set_dir / "train")  # fmt: skip
    out = []
    for m, tr, r in zip(members, trackers, results, strict=True):
        tr.log_artifact(r.policy_path)
        tr.log_artifact(write_curves(r.curves, m.job_dir / "train" / "curves.csv"), "train")
        out.append(Trained(r.policy, r.norm_state, r.train_time_s, r.cpu_pct,
                           mon.cpu_s / len(members), batched_policy=r.batched_policy))  # fmt: skip
    return out


def evaluate_members(members: list[Member], trained: list) -> list:
    """The evaluation suite of every member at once (:func:`cps_bench.evaluation.evaluate.evaluate_seeds`):
    one env per group of scenarios, each seed's groups with its seed's draws and its own policy (each
    applied to its group: the exact single-seed evaluation, which ``policy.pt`` reproduces).
    """
    from cps_bench.evaluation.evaluate import evaluate_seeds
    from cps_bench.records.monitor import CPUMonitor
    from cps_bench.runner.job_steps import say

    cfg = members[0].cfg
    say(
        f"[cps_bench] evaluating seeds {[m.seed for m in members]} on "
        f"{', '.join(cfg.eval.scenarios)} ({cfg.eval.episodes} episodes each)"
    )
    trained_ = cfg.algo.name != "none"
    seed_everything(members[0].seed)
    with CPUMonitor() as mon:
        evs = evaluate_seeds(
            cfg,
            [m.seed for m in members],
            policies=[t.policy for t in trained] if trained_ else None,
            norm_states=[t.norm_state for t in trained] if trained_ else None,
            train_time_s=[t.train_time_s for t in trained],
            cpu_pct=[t.cpu_pct for t in trained],
            train_cpu_s=[t.train_cpu_s for t in trained],
            progress=say,
        )
    if not trained_:  # no training phase: cpu_pct of the evaluation
        for ev in evs:
            for row in ev.rows:
                row["cpu_pct"] = mon.mean_pct
    return evs


# --------------------------------------------------------------------------- the set job


def check_start(members: list[Member], set_dir: Path, key: str) -> dict[int, str | None]:
    """What a set checks before its work (:func:`cps_bench.run.start_job` for a set): the
    set's storage, each seed's folder left RUNNING by a dead process, the set's checkpoint.
    Returns the MLflow run each seed continues (``train.resume=true``), or None."""
    from cps_bench.agents.loop import CHECKPOINT, read_checkpoint
    from cps_bench.runner.job_steps import check_storage, say, tracking_uri

    cfg, seeds = members[0].cfg, [m.seed for m in members]
    check_storage(cfg, set_dir, key, seeds=len(seeds))
    uri = tracking_uri(cfg) if cfg.tracking.enabled else None
    runs = {m.seed: jobs.take_over(m.job_dir, uri, key, say) for m in members}
    if cfg.train.resume and cfg.algo.name != "none":
        read_checkpoint(set_dir / "train" / CHECKPOINT, cfg, seeds, warn=False)
    return runs if cfg.train.resume and cfg.tracking.enabled else {}


def start_members(
    members: list[Member], set_dir: Path, parent: str | None, stack, resume: dict | None = None
) -> list:
    """Member dirs, ``RUNNING`` states and one open tracker (MLflow run) per member
    (``resume``: the run each seed continues)."""
    from cps_bench.records import tracking
    from cps_bench.runner.job_steps import job_tags

    trackers = []
    for m in members:
        write_member_hydra(set_dir, m)
        uri = m.cfg.tracking.uri or tracking.default_uri()
        jobs.write_state(m.job_dir, status="RUNNING", name=m.name, config_hash=m.chash,
                         started=time.time(), uri=uri, experiment=m.cfg.tracking.experiment,
                         parent_run_id=parent, seed_set=str(set_dir),
                         **jobs.process_identity(), **jobs.CLEARED)  # fmt: skip
        params = tracking.flatten(OmegaConf.to_container(m.dcfg, resolve=True))
        tr = tracking.Tracker(uri, m.cfg.tracking.experiment, m.name, params=params,
                              tags={**job_tags(m.cfg, m.job_dir, m.chash), "seed_set": set_dir.name},
                              parent_run_id=parent, enabled=m.cfg.tracking.enabled,
                              resume_run_id=(resume or {}).get(m.seed))  # fmt: skip
        stack.enter_context(tr)
        jobs.write_state(m.job_dir, run_id=tr.run_id)
        trackers.append(tr)
    return trackers


def execute_set(dcfg: DictConfig, job_dir: Path, *, parent: str | None = None,
                only: list[int] | None = None, key: str | None = None) -> list[dict]:  # fmt: skip
    """Run the seed set ``dcfg`` into ``job_dir`` (the seeds in ``only``, default all).

    Returns the ``all`` KPI row of every member run. Before any work it checks
    :func:`check_start` (``key``: the setting naming the job's folder, for its errors).
    """
    import torch

    from cps_bench.runner.job_steps import log_results, say

    torch.set_num_threads(to_object(dcfg).threads)
    every = members_of(dcfg, job_dir)
    members = [m for m in every if only is None or m.seed in only]
    resume = check_start(members, job_dir, key or f"hydra.run.dir={job_dir}")
    t_job = time.perf_counter()
    names = [m.job_dir.name for m in every]
    jobs.write_state(job_dir, status="RUNNING", name=set_name(members), members=names,
                     running=[m.seed for m in members], started=time.time(),
                     **jobs.process_identity())  # fmt: skip
    say(f"[cps_bench] seed set {set_name(members)} ({len(members)} seeds) -> {job_dir}")
    with contextlib.ExitStack() as stack:
        trackers = start_members(members, job_dir, parent, stack, resume)
        trained = train_members(members, trackers, job_dir)
        t_eval = time.perf_counter()
        evs = evaluate_members(members, trained)
        eval_s = time.perf_counter() - t_eval
        for m, tr, ev in zip(members, trackers, evs, strict=True):
            log_results(tr, ev, m.job_dir, m.name)
        wall = time.perf_counter() - t_job
        for tr in trackers:
            tr.log_metrics({"job/wall_time_s": wall / len(members),
                            "job/eval_time_s": eval_s / len(members),
                            "job/set_wall_time_s": wall, "job/tracking_overhead_s": tr.overhead_s})  # fmt: skip
    finish_members(members, trackers, trained, evs, wall=time.perf_counter() - t_job, eval_s=eval_s)
    rows = [ev.all_row for ev in evs]
    best = min(range(len(rows)), key=lambda i: float(rows[i]["mse"]))
    jobs.write_state(job_dir, status="FINISHED", ended=time.time(),
                     duration_s=time.perf_counter() - t_job, mse=float(rows[best]["mse"]),
                     best=members[best].name)  # fmt: skip
    return rows


def finish_members(members, trackers, trained, evs, *, wall: float, eval_s: float) -> None:
    """Every member's ``timing.json`` (its share of the set's times) and ``FINISHED`` state."""
    from cps_bench.runner.job_steps import finish_state

    n = len(members)
    for m, tr, t, ev in zip(members, trackers, trained, evs, strict=True):
        timing = {
            "wall_time_s": wall / n,
            "train_time_s": t.train_time_s,
            "train_cpu_s": t.train_cpu_s,
            "eval_time_s": eval_s / n,
            "tracking_overhead_s": tr.overhead_s,
            "set_wall_time_s": wall,
            "set_eval_time_s": eval_s,
            "set_seeds": n,
        }
        atomic.write_text(m.job_dir / "timing.json", json.dumps(timing, indent=2))
        finish_state(m.job_dir, tr, ev.all_row, wall / n)


def set_name(members: list[Member]) -> str:
    """``pid__ppo__lya__s0-4``: a member's run name with the set's seed label."""
    from cps_bench.config.registry import seed_label

    head = members[0].name.rsplit("__s", 1)[0]
    return f"{head}__{seed_label(members[0].seed, [m.seed for m in members])}"


# --------------------------------------------------------------------------- sweeps


def unfinished_seeds(dcfg: DictConfig, job_dir: Path, parent: str | None) -> list[int]:
    """The seeds of the set whose run has not FINISHED before in this sweep (all, first time)."""
    from cps_bench.runner.job_steps import finished_before

    return [
        m.seed
        for m in members_of(dcfg, job_dir)
        if finished_before(m.dcfg, m.job_dir, parent) is None
    ]
