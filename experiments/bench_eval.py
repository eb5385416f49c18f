"""Evaluation rollouts: ``run_scenario``'s explicit step loop against ``env.rollout``.

For each controller, one scenario's ``eval.episodes`` episodes are recorded two ways, in the
same process and interleaved (the order alternates per repeat):

* ``loop``: :func:`cps_bench.evaluate.run_scenario` (policy, ``env.step``, read the step's
  fields, carry ``td["next"]`` on), what the evaluation runs;
* ``rollout``: the same episodes as one ``env.rollout(N, policy,
  break_when_any_done=False)`` from an explicit reset, the fields read from the stacked
  result (TorchRL's ``step_mdp`` on every step, a stack of every key at the end).

Both include building the environment and the scenario's KPIs, and give identical KPIs
(checked; ``tests/test_evaluate_rollout.py`` checks the trajectories bit for bit). Medians
over repeats of the wall and the CPU time (``time.process_time``, one torch thread);
``ratio`` is rollout / loop (> 1: the rollout is slower).

    python experiments/bench_eval.py --out experiments/results/bench_eval.json
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from cps_bench import kpi
from cps_bench.assembly import make_env
from cps_bench.config import load
from cps_bench.controllers.base import controller_of
from cps_bench.envs.attacks import Attack
from cps_bench.evaluate import run_scenario, zero_policy
from cps_bench.scenarios import scenario_config


@torch.no_grad()
def rollout_scenario(cfg, scenario: str, seed: int) -> dict[str, float]:
    """One scenario as one ``env.rollout``; its KPIs (no detector)."""
    cfg_sc = scenario_config(cfg, scenario)
    env = make_env(cfg_sc, cfg.eval.episodes, attacks=[cfg_sc.attack.name], seed=seed)
    controller_of(env).freeze_norm(True)
    td = env.reset()
    attack = next(t for t in env.transform if isinstance(t, Attack))
    k_a, k_b = attack.k_a.numpy().copy(), attack.k_b.numpy().copy()
    roll = env.rollout(
        cfg.episode.steps, zero_policy(env), tensordict=td, auto_reset=False,
        break_when_any_done=False,
    )  # fmt: skip
    r, y = roll["ref", "r"].double().numpy(), roll["plant", "y"].double().numpy()
    u = roll["next", "plant", "u"].double().numpy()
    return kpi.episode_kpis(
        r, y, u, Ts=cfg.plant.Ts, k_a=k_a, k_b=k_b, pre_window=cfg.kpi.pre_window,
        post_delay=cfg.kpi.post_delay, e_tol=cfg.kpi.e_tol, mam_limits=tuple(cfg.kpi.mam_limits),
    )  # fmt: skip


def timed(fn) -> tuple[float, float, object]:
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return time.perf_counter() - t0, time.process_time() - c0, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controllers", default="pid,mpc,adaptive,koopman")
    ap.add_argument("--scenario", default="fdi")
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    results = {}
    print(f"{'controller':<10} {'rollout s':>10} {'loop s':>10} {'ratio':>7} {'ratio CPU':>10}")
    for name in args.controllers.split(","):
        cfg = load([f"controller={name}", f"eval.episodes={args.episodes}"])
        runs = {
            "loop": lambda cfg=cfg: (
                run_scenario(cfg, args.scenario, policy=None, norm_state=None, seed=1).kpis
            ),
            "rollout": lambda cfg=cfg: rollout_scenario(cfg, args.scenario, seed=1),
        }
        times: dict[str, list[tuple[float, float]]] = {k: [] for k in runs}
        kpis = {}
        for rep in range(args.repeats + 1):
            for k in runs if rep % 2 else reversed(list(runs)):
                wall, cpu, kpis[k] = timed(runs[k])
                if rep:  # the first repeat warms up
                    times[k].append((wall, cpu))
        same = all(
            kpis["rollout"][k] == kpis["loop"][k]
            or (np.isnan(kpis["rollout"][k]) and np.isnan(kpis["loop"][k]))
            for k in kpis["loop"]
        )
        med = {k: [statistics.median(t[i] for t in v) for i in (0, 1)] for k, v in times.items()}
        results[name] = {
            "rollout_wall_s": med["rollout"][0],
            "loop_wall_s": med["loop"][0],
            "rollout_cpu_s": med["rollout"][1],
            "loop_cpu_s": med["loop"][1],
            "ratio_wall": med["rollout"][0] / med["loop"][0],
            "ratio_cpu": med["rollout"][1] / med["loop"][1],
            "kpis_identical": same,
            "times_s": {k: [t[0] for t in v] for k, v in times.items()},
        }
        r = results[name]
        print(
            f"{name:<10} {r['rollout_wall_s']:>10.3f} {r['loop_wall_s']:>10.3f} "
            f"{r['ratio_wall']:>7.3f} {r['ratio_cpu']:>10.3f}" + ("" if same else "  KPIs DIFFER")
        )
    if args.out is not None:
        meta = {
            "scenario": args.scenario,
            "episodes": args.episodes,
            "repeats": args.repeats,
            "torch": torch.__version__,
            "python": platform.python_version(),
        }
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"meta": meta, "results": results}, indent=2))
        print(f"saved {args.out}")


if __name__ == "__main__":
    main()
