"""What the benchmarks share: the training benchmarks' summary (bench_ppo.py,
bench_ddpg.py); timing a call, the medians of its repeats and the command line of the
seed-set training benchmarks (bench_seed_train.py, bench_env_train.py); the arguments and
the interleaved timing of the per-size step benchmarks (bench_fused_step.py,
bench_env_compile.py, op_floor.py); the comparison of nested results (state dicts,
checkpoints)."""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch


def summarise(times: dict[str, list[tuple[float, float]]], frames: int) -> dict:
    """Env-steps/s per variant from the medians of wall and CPU time, and ratios to ours.

    ``times[variant]`` holds one ``(wall_s, cpu_s)`` per repeat. The CPU time
    (``time.process_time``, one torch thread) is what a run costs whatever else the machine
    runs; the wall time is what a user waits on an idle machine. ``ratio_torchrl_over_<v>``
    > 1 means ours is faster.
    """
    out: dict = {}
    for v, ts in times.items():
        out[f"{v}_steps_per_s"] = frames / statistics.median(t[0] for t in ts)
        out[f"{v}_cpu_steps_per_s"] = frames / statistics.median(t[1] for t in ts)
    if "torchrl" in times:
        for v in times:
            if v != "torchrl" and not v.startswith("torchrl_"):
                for kind in ("", "cpu_"):
                    out[f"ratio_{kind}torchrl_over_{v}"] = (
                        out[f"torchrl_{kind}steps_per_s"] / out[f"{v}_{kind}steps_per_s"]
                    )
    out["times_s"] = {v: [t[0] for t in ts] for v, ts in times.items()}
    out["cpu_s"] = {v: [t[1] for t in ts] for v, ts in times.items()}
    return out


def timed(fn) -> tuple[float, float]:
    """``(CPU s, wall s)`` of one call of ``fn``: ``time.process_time`` and ``perf_counter``."""
    c0, w0 = time.process_time(), time.perf_counter()
    fn()
    return time.process_time() - c0, time.perf_counter() - w0


def seed_train_main(doc: str, bench, *, repeats: int) -> dict:
    """The command line of a seed-set training benchmark: ``--seeds`` (how many, from 0),
    ``--frames`` (per seed), ``--repeats``, ``--algos`` and ``--out``; runs
    ``bench(algo, frames, seeds, repeats)`` for each algorithm on one torch thread, prints
    the result and writes it to ``--out``; returns it."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--frames", type=int, default=24_000)
    ap.add_argument("--repeats", type=int, default=repeats)
    ap.add_argument("--algos", nargs="+", default=["ppo", "ddpg"])
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    seeds = list(range(args.seeds))
    out = {
        "seeds": seeds,
        "repeats": args.repeats,
        "threads": 1,
        "results": [bench(a, args.frames, seeds, args.repeats) for a in args.algos],
    }
    print(json.dumps(out, indent=2))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=2) + "\n")
    return out


def size_parser(doc: str, *, min_time: float, rounds: int) -> argparse.ArgumentParser:
    """The arguments of the per-size step benchmarks: ``--sizes`` (episodes, comma-separated),
    ``--min-time`` (CPU seconds per side and size), ``--rounds`` (interleaved blocks) and
    ``--out`` (the JSON to write); the description is ``doc``'s first line."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--sizes", default="16,4096")
    ap.add_argument("--min-time", type=float, default=min_time, help="CPU s per side and size")
    ap.add_argument("--rounds", type=int, default=rounds, help="interleaved timing blocks")
    ap.add_argument("--out", type=Path, default=None)
    return ap


def interleaved_cpu_ms(
    fns: dict,
    *,
    min_time: float,
    rounds: int,
    calibrate: str,
    warmup: int = 20,
    clock=time.process_time,
) -> tuple[dict[str, float], int]:
    """Median CPU ms per call of each no-argument call in ``fns``, and the calls per block.

    Each side is called ``warmup`` times, then ``rounds`` rounds time one block of every side
    in turn (machine noise hits all sides alike); the block size comes from the time of
    ``fns[calibrate]``, so that side gets about ``min_time`` CPU seconds in all. ``clock``:
    ``time.perf_counter`` gives wall ms instead (what several threads shorten; their CPU time
    adds up).
    """
    for f in fns.values():
        for _ in range(warmup):
            f()
    c0 = clock()
    for _ in range(warmup):
        fns[calibrate]()
    n = max(20, int(min_time / rounds / max((clock() - c0) / warmup, 1e-6)))
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(rounds):
        for name, f in fns.items():
            c0 = clock()
            for _ in range(n):
                f()
            times[name].append((clock() - c0) / n * 1e3)
    return {name: statistics.median(t) for name, t in times.items()}, n


def medians(times: dict[str, list[tuple[float, float]]]) -> dict:
    """``{side: {cpu_s, wall_s (medians), runs}}`` of the :func:`timed` pairs of each side."""
    return {
        name: {
            "cpu_s": statistics.median(c for c, _ in v),
            "wall_s": statistics.median(w for _, w in v),
            "runs": [{"cpu_s": c, "wall_s": w} for c, w in v],
        }
        for name, v in times.items()
    }


def tree_diff(a, b, path: str = "", *, ordered: bool = False) -> list[str]:
    """The paths where two nested structures (dicts, lists, tuples, tensors, plain values)
    differ; tensors are equal with the same dtype and ``torch.equal``. ``ordered``: a dict's
    keys must also come in the same order."""
    if isinstance(a, torch.Tensor):
        same = isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
        return [] if same else [path]
    if isinstance(a, dict):
        if not isinstance(b, dict) or set(a) != set(b):
            return [f"{path}: keys {sorted(map(str, set(a) ^ set(b or {})))}"]
        if ordered and list(a) != list(b):
            return [f"{path}: key order"]
        return [d for k in a for d in tree_diff(a[k], b[k], f"{path}/{k}", ordered=ordered)]
    if isinstance(a, (list, tuple)):
        if not isinstance(b, (list, tuple)) or len(a) != len(b):
            return [f"{path}: length"]
        return [
            d
            for i, (x, y) in enumerate(zip(a, b))
            for d in tree_diff(x, y, f"{path}[{i}]", ordered=ordered)
        ]
    return [] if a == b else [f"{path}: {a!r} != {b!r}"]
