"""Env-steps/s of ``make_env``'s environment against a plain numpy kernel and TorchRL's own step.

The full environment (LPV plant → lossy channel → attack mix → RL-PID wrapper → lya
reward) is stepped with random actions through ``step_and_maybe_reset``. Beside it, in
the same process and interleaved:

* ``numpy``: ``experiments/numpy_env.py``'s ``CPSKernel``, the same arithmetic written as
  plain numpy (float64, draws per step), what a user without TorchRL would write; the
  comparison the environment is measured against;
* ``transforms``: the same environment stepped by TorchRL's transform machinery
  (``TransformedEnv``'s step, ``_StepMDP``, ``batch_size`` and ``device`` over the same
  transforms: ``experiments.rollout_digest.torchrl_step``), bit for bit the same numbers;
* ``floor`` / ``floor_base``: ``experiments/env_floor.py``'s envs of the same specs that
  compute nothing, with and without a transform (TorchRL's cost per step alone).

The table gives the median over timing blocks and the full env's speed over the numpy
kernel's (``full/numpy``, ≥ 1 is faster) and over TorchRL's step (``full/transforms``); the
JSON also has the CPU time per step (``time.process_time``), which a loaded machine
inflates less than the wall time (with one torch thread the two agree on an idle one).

    python benchmarks/bench_env.py --out benchmarks/results/bench_env.json
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

from cps_bench.config.schema import load
from cps_bench.controllers.assembly import make_env

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.env_floor import floor_env, floor_transformed_env  # noqa: E402
from experiments.numpy_env import PAPER_TASK, CPSKernel  # noqa: E402
from experiments.rollout_digest import torchrl_step  # noqa: E402


def time_blocks(fn, n_steps: int, blocks: int) -> list[tuple[float, float]]:
    """``(wall, CPU)`` seconds per call of ``fn``, one pair per block of ``n_steps`` calls."""
    out = []
    for _ in range(blocks):
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(n_steps):
            fn()
        out.append(((time.perf_counter() - t0) / n_steps, (time.process_time() - c0) / n_steps))
    return out


def stepper(env, actions):
    """``step_and_maybe_reset`` of ``env`` with the cycled ``actions``, as a no-argument call."""
    state = {"td": env.reset(), "i": 0}

    def fn():
        td = state["td"]
        td.set("action", actions[state["i"] & 7])
        state["i"] += 1
        _, state["td"] = env.step_and_maybe_reset(td)

    return fn


def variants(num_envs: int, cfg) -> dict:
    """The timed calls: ``{name: no-argument step}``, every one on its own env."""
    torch.manual_seed(0)
    env = make_env(cfg, num_envs, attacks=cfg.train.attacks)
    actions = [env.action_spec.rand() for _ in range(8)]
    out = {"full": stepper(env, actions)}
    generic = torchrl_step(make_env(cfg, num_envs, attacks=cfg.train.attacks))
    out["transforms"] = stepper(generic, actions)
    n = cfg.episode.steps
    spec_env = make_env(cfg, num_envs, attacks=cfg.train.attacks)
    out["floor"] = stepper(floor_transformed_env(spec_env, n), actions)
    out["floor_base"] = stepper(floor_env(spec_env, n), actions)
    for dt in ("float64", "float32"):
        kern = CPSKernel(cfg, num_envs, list(cfg.train.attacks), dtype=dt)
        kern.reset()
        np_actions = [a.numpy().astype(dt) for a in actions]
        out[f"numpy_{dt}"] = kernel_stepper(kern, np_actions)
    return out


def kernel_stepper(kern, np_actions):
    """One kernel step (reset at the last step of an episode), as a no-argument call."""
    state = {"m": 0}

    def np_fn():
        _, _, last = kern.step(np_actions[state["m"] & 7])
        state["m"] += 1
        if last:
            kern.reset()

    return np_fn


NUMPY = "numpy_float64"  # the reference kernel (float64, as the numpy env is written)


def bench(num_envs: int, min_time: float, cfg, rounds: int = 5) -> dict:
    """Median wall and CPU ms per step of every variant, interleaved over ``rounds``."""
    fns = variants(num_envs, cfg)
    for f in fns.values():  # warm-up
        for _ in range(20):
            f()
    t0 = time.perf_counter()
    fns["full"]()
    per = max(time.perf_counter() - t0, 1e-6)
    n_steps = max(5, min(2000, int(min_time / rounds / per)))
    times: dict[str, list] = {name: [] for name in fns}
    for _ in range(rounds):  # interleave so machine noise hits all alike
        for name, f in fns.items():
            times[name] += time_blocks(f, n_steps, 1)
    row: dict = {"num_envs": num_envs, "steps_per_block": n_steps, "rounds": rounds}
    for name, t in times.items():
        wall = statistics.median(w for w, _ in t)
        cpu = statistics.median(c for _, c in t)
        row[f"{name}_ms_per_step"] = wall * 1e3
        row[f"{name}_cpu_ms_per_step"] = cpu * 1e3
        row[f"{name}_steps_per_s"] = num_envs / wall
    for name in fns:
        if name != NUMPY:  # speed relative to the float64 kernel, >= 1: faster
            row[f"{name}_over_numpy_speed"] = (
                row[f"{NUMPY}_ms_per_step"] / row[f"{name}_ms_per_step"]
            )
            row[f"{name}_over_numpy_speed_cpu"] = (
                row[f"{NUMPY}_cpu_ms_per_step"] / row[f"{name}_cpu_ms_per_step"]
            )
    # the same ratio per round (each variant's block beside the kernel's in that round),
    # median and range: steadier than the ratio of medians on a machine whose speed drifts
    for name in fns:
        if name != NUMPY:
            per_round = sorted(n[0] / v[0] for n, v in zip(times[NUMPY], times[name]))
            row[f"{name}_over_numpy_speed_paired"] = statistics.median(per_round)
            row[f"{name}_over_numpy_speed_paired_range"] = [per_round[0], per_round[-1]]
    row["full_over_numpy32_speed"] = row["numpy_float32_ms_per_step"] / row["full_ms_per_step"]
    row["full_over_transforms_speed"] = row["transforms_ms_per_step"] / row["full_ms_per_step"]
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benchmarks/results/bench_env.json")
    ap.add_argument("--sizes", default="16,4096")
    ap.add_argument("--min-time", type=float, default=1.0, help="seconds per variant and size")
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--rounds", type=int, default=5, help="interleaved timing blocks per variant")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = load(["controller=pid", "reward=lya", "channel=lossy", *PAPER_TASK])
    rows = []
    names = (
        "full", "transforms", "floor", "floor_base", "numpy_float64", "numpy_float32",
    )  # fmt: skip
    print(
        f"{'num_envs':>9} "
        + " ".join(f"{n + ' ms':>18}" for n in names)
        + "  full/numpy64 full/numpy32 full/numpy64 paired full/transforms"
    )
    for n in [int(s) for s in args.sizes.split(",")]:
        row = bench(n, args.min_time, cfg, args.rounds)
        rows.append(row)
        cells = " ".join(f"{row[f'{m}_ms_per_step']:>18.3f}" for m in names)
        ratios = f"{row['full_over_numpy_speed']:>12.2f} {row['full_over_numpy32_speed']:>11.2f}"
        ratios += f" {row['full_over_numpy_speed_paired']:>19.2f}"
        ratios += f" {row['full_over_transforms_speed']:>15.2f}"
        print(f"{n:>9} {cells}  {ratios}", flush=True)
    result = {
        "env": "lpv + lossy channel + attack mix + RL-PID + lya reward, random actions",
        "threads": args.threads,
        "torch": torch.__version__,
        "machine": platform.processor() or platform.machine(),
        "rows": rows,
    }
    with open(args.out, "w") as f:
        json.dump(result, f, indent=2)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
