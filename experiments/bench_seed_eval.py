"""Evaluating a seed set: the seeds one after the other against ``evaluate_seeds`` (one env per scenario).

For each case, the evaluation of ``--seeds`` seeds of one configuration two ways, in the
same process and interleaved (the order alternates per repeat):

* ``sequential``: ``evaluate(cfg with seed=s, policy=policies[s], norm_state=...)`` for
  every seed, what a sweep's jobs do today (one per process);
* ``per_scenario``: :func:`cps_bench.evaluate.evaluate_seeds` with one env of ``seeds x
  eval.episodes`` episodes per scenario (each seed's own policy through ``GroupedPolicy``),
  what it did before the scenarios were grouped;
* ``batched``: :func:`cps_bench.evaluate.evaluate_seeds` as it is: one env for all seeds and
  for each group of scenarios that can run side by side
  (:func:`cps_bench.evaluate.scenario_batches`; 2 envs for the paper's 13 scenarios: sensor,
  actuator).

Cases: the fixed PID, the fixed MPC and Koopman (baselines, zero action) and ``pid_policy``, RL-PID
with a trained-like policy per seed (a random 2x64 tanh actor, the size of PPO's, and the
normaliser statistics of a few hundred training steps of that seed). Both sides include
building the environments, the KPIs and the per-seed step-time episode at batch size 1;
``identical`` says whether every non-timing KPI of every row is the same for every seed.
Medians over ``--repeats`` of the CPU time (``time.process_time``, one torch thread) and
the wall time; ``speedup`` is sequential / batched, ``speedup_vs_per_scenario`` per_scenario /
batched.

    python experiments/bench_seed_eval.py --out experiments/results/bench_seed_eval.json
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import time
from dataclasses import replace
from pathlib import Path
from unittest import mock

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from cps_bench import evaluate as evaluate_module
from cps_bench.config import load
from cps_bench.controllers.base import controller_of
from cps_bench.evaluate import evaluate, evaluate_seeds
from cps_bench.training import make_train_env

TIMING = {"step_time_max_ms", "step_time_mean_ms", "step_time_p99_ms"}
CASES = {
    "pid": (["controller=pid", "algo=none"], False),
    "mpc": (["controller=mpc", "algo=none"], False),
    "pid_policy": (["controller=pid", "algo=ppo"], True),
    "koopman": (["controller=koopman", "algo=none"], False),
}


def actor(obs_dim: int, act_dim: int, high: torch.Tensor, seed: int) -> TensorDictModule:
    """A random deterministic actor of PPO's size: 2x64 tanh, tanh output on the bounds."""
    torch.manual_seed(seed)
    net = nn.Sequential(
        nn.Linear(obs_dim, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, act_dim)
    )

    class Bounded(nn.Module):
        def forward(self, obs):
            return torch.tanh(net(obs)) * high

    return TensorDictModule(Bounded(), in_keys=["observation"], out_keys=["action"]).eval()


def trained_like(cfg, seeds: list[int]) -> tuple[list, list]:
    """Per seed: a random actor and the normaliser state of 300 zero-action training steps."""
    policies, norms = [], []
    for s in seeds:
        env = make_train_env(replace(cfg, seed=s))
        td = env.reset()
        with torch.no_grad():
            for _ in range(300):
                td.set("action", torch.zeros(env.action_spec.shape))
                _, td = env.step_and_maybe_reset(td)
        w = controller_of(env)
        norms.append(w.norm.state_dict())
        policies.append(actor(w.obs_dim, w.action_dim, w.action_high, 100 + s))
    return policies, norms


def same_rows(a, b) -> bool:
    for ra, rb in zip(a.rows, b.rows, strict=True):
        for k, v in rb.items():
            if k in TIMING:
                continue
            w = ra[k]
            if not (w == v or (isinstance(v, float) and math.isnan(v) and math.isnan(w))):
                return False
    return True


def timed(fn) -> tuple[float, float, object]:
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return time.perf_counter() - t0, time.process_time() - c0, out


def run_case(name: str, args, seeds: list[int]) -> dict:
    overrides, trained = CASES[name]
    cfg = load([*overrides, f"eval.episodes={args.episodes}", *args.overrides])
    policies, norms = trained_like(cfg, seeds) if trained else ([None] * len(seeds), None)
    norm_of = norms if norms is not None else [None] * len(seeds)

    def sequential():
        return [
            evaluate(replace(cfg, seed=s), policy=policies[k], norm_state=norm_of[k])
            for k, s in enumerate(seeds)
        ]

    def batched():
        pol = policies if trained else None
        return evaluate_seeds(cfg, seeds, policies=pol, norm_states=norms)

    def per_scenario():
        one_each = lambda cfg_, names: [[n] for n in names]  # noqa: E731
        with mock.patch.object(evaluate_module, "scenario_batches", one_each):
            return batched()

    runs = {"sequential": sequential, "per_scenario": per_scenario, "batched": batched}
    times: dict[str, list[tuple[float, float]]] = {k: [] for k in runs}
    outs = {}
    for rep in range(args.repeats):
        for k in runs if rep % 2 == 0 else reversed(list(runs)):
            wall, cpu, outs[k] = timed(runs[k])
            times[k].append((wall, cpu))
    identical = all(
        same_rows(a, b) and same_rows(c, b)
        for a, b, c in zip(outs["batched"], outs["sequential"], outs["per_scenario"])
    )
    med = {k: [statistics.median(t[i] for t in v) for i in (0, 1)] for k, v in times.items()}
    return {
        "sequential_wall_s": med["sequential"][0],
        "batched_wall_s": med["batched"][0],
        "sequential_cpu_s": med["sequential"][1],
        "batched_cpu_s": med["batched"][1],
        "speedup_cpu": med["sequential"][1] / med["batched"][1],
        "speedup_wall": med["sequential"][0] / med["batched"][0],
        "per_scenario_wall_s": med["per_scenario"][0],
        "per_scenario_cpu_s": med["per_scenario"][1],
        "speedup_vs_per_scenario_cpu": med["per_scenario"][1] / med["batched"][1],
        "speedup_vs_per_scenario_wall": med["per_scenario"][0] / med["batched"][0],
        "identical": identical,
        "cpu_s": {k: [t[1] for t in v] for k, v in times.items()},
        "wall_s": {k: [t[0] for t in v] for k, v in times.items()},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument(
        "overrides", nargs="*", help="config overrides, e.g. eval.scenarios=[fdi,noise]"
    )
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    seeds = list(range(args.seeds))
    results = {}
    print(
        f"{'case':<11} {'seq CPU s':>10} {'per-sc CPU s':>13} {'batch CPU s':>12} "
        f"{'seq/batch':>10} {'per-sc/batch':>13}"
    )
    for name in args.cases.split(","):
        r = results[name] = run_case(name, args, seeds)
        print(
            f"{name:<11} {r['sequential_cpu_s']:>10.2f} {r['per_scenario_cpu_s']:>13.2f} "
            f"{r['batched_cpu_s']:>12.2f} {r['speedup_cpu']:>10.2f} "
            f"{r['speedup_vs_per_scenario_cpu']:>13.2f}"
            + ("" if r["identical"] else "  KPIs DIFFER"),
            flush=True,
        )
    if args.out is not None:
        meta = {
            "seeds": seeds,
            "episodes": args.episodes,
            "repeats": args.repeats,
            "overrides": args.overrides,
            "torch": torch.__version__,
            "python": platform.python_version(),
            "threads": torch.get_num_threads(),
        }
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"meta": meta, "results": results}, indent=2))
        print(f"saved {args.out}")


if __name__ == "__main__":
    main()
