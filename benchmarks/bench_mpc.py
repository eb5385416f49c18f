"""Benchmark the MPC QP solvers in a closed loop with weights that change every step.

Plant ``x+ = a x + b u`` with a true time constant of 2.4 s against the nominal 2.0 s, reference
a square wave between 1 and 2, ``w_y`` and ``w_du`` drawn log-uniform every step. The loop is
driven by the fast exact solution; on every visited state the cvxpy DPP reference, the fast path
and Clarabel's own API are all timed, and the batched torch path is timed on a batch of 1024 of
the visited states (time per instance = batch time / 1024).

    .venv/bin/python benchmarks/bench_mpc.py --out benchmarks/results/bench_mpc.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from cps_bench.controllers.mpc_qp import MPCQP

TS, K, TAU_NOM, TAU_TRUE = 0.1, 1.5, 2.0, 2.4
U_MIN, U_MAX = 0.0, 10.0
BATCH = 1024
PERIOD = 50  # steps between reference steps
HORIZONS = ((20, 5), (10, 10))


def timed(fn, *args) -> tuple[np.ndarray, bool, float]:
    t0 = time.perf_counter_ns()
    u, ok = fn(*args)
    return u, ok, (time.perf_counter_ns() - t0) / 1e3


def row(method: str, ny: int, nu: int, times_us: list[float], diff: float) -> dict:
    return {
        "method": method,
        "ny": ny,
        "nu": nu,
        "median_us": float(np.median(times_us)),
        "p99_us": float(np.percentile(times_us, 99)),
        "max_abs_diff": float(diff),
    }


def bench_horizon(ny: int, nu: int, steps: int, reps: int, seed: int) -> list[dict]:
    a, b = 1 - TS / TAU_NOM, TS * K / TAU_NOM
    a_true, b_true = 1 - TS / TAU_TRUE, TS * K / TAU_TRUE
    qp = MPCQP([[a]], [[b]], [[1.0]], ny=ny, nu=nu, u_min=U_MIN, u_max=U_MAX)
    rng = np.random.default_rng(seed)
    w_y = np.exp(rng.uniform(np.log(0.1), np.log(100.0), steps))
    w_du = np.exp(rng.uniform(np.log(0.01), np.log(10.0), steps))
    for _ in range(5):  # warm-up: cvxpy canonicalisation, Clarabel set-up
        for solve in (qp.solve_cvxpy, qp.solve_fast, qp.solve_clarabel):
            solve(0.5, 1.0, 0.5, 1.0, 1.0)

    x, u_prev = 0.0, 0.0
    t = {"cvxpy_dpp": [], "fast": [], "clarabel_direct": []}
    u0 = {k: [] for k in t}
    states = []
    n_bad = n_sat = 0
    for k in range(steps):
        r = 1.0 if (k // PERIOD) % 2 == 0 else 2.0  # square wave stepping 1 -> 2 -> 1 ...
        args = (x, r, u_prev, w_y[k], w_du[k])
        states.append(args)
        for name, solve in (
            ("cvxpy_dpp", qp.solve_cvxpy),
            ("fast", qp.solve_fast),
            ("clarabel_direct", qp.solve_clarabel),
        ):
            u, ok, dt = timed(solve, *args)
            n_bad += not ok
            t[name].append(dt)
            u0[name].append(u[0])
            if name == "fast":
                n_sat += bool(((u <= U_MIN) | (u >= U_MAX)).any())
        u_apply = u0["fast"][-1]
        x = a_true * x + b_true * u_apply
        u_prev = u_apply
    ref = np.array(u0["cvxpy_dpp"])
    rows = [row(name, ny, nu, t[name], np.abs(np.array(u0[name]) - ref).max()) for name in t]

    idx = np.resize(np.arange(steps), BATCH)
    cols = list(zip(*states, strict=True))
    batch = [torch.tensor(np.asarray(c, dtype=float)[idx]) for c in cols]
    batch[0] = batch[0][:, None]
    qp.solve_batch(*batch)  # warm-up
    per_solve, diff = [], 0.0
    for _ in range(reps):
        t0 = time.perf_counter_ns()
        ub, ok = qp.solve_batch(*batch)
        per_solve.append((time.perf_counter_ns() - t0) / 1e3 / BATCH)
        n_bad += int((~ok).sum())
        diff = max(diff, float(np.abs(ub.numpy() - ref[idx]).max()))
    rows.append(row("fast_batch", ny, nu, per_solve, diff))
    print(
        f"  ({ny},{nu}): {steps} steps, final y={x:.3f}, steps with a bound active={n_sat}, not-ok solves={n_bad}, "
        f"clarabel rescues={qp.clarabel_calls}, fallbacks={qp.fallbacks}"
    )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="JSON results file")
    ap.add_argument("--steps", type=int, default=400, help="closed-loop steps per horizon")
    ap.add_argument("--reps", type=int, default=30, help="repetitions of the batched solve")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)

    rows: list[dict] = []
    for ny, nu in HORIZONS:
        rows += bench_horizon(ny, nu, args.steps, args.reps, args.seed)
    med = {(c["method"], c["ny"], c["nu"]): c["median_us"] for c in rows}
    speedup = {
        f"{ny}x{nu}": med[("cvxpy_dpp", ny, nu)] / med[("fast", ny, nu)] for ny, nu in HORIZONS
    }

    print(f"\n{'method':<16}{'Ny':>4}{'Nu':>4}{'median_us':>12}{'p99_us':>12}{'max_abs_diff':>14}")
    for c in rows:
        print(
            f"{c['method']:<16}{c['ny']:>4}{c['nu']:>4}{c['median_us']:>12.2f}"
            f"{c['p99_us']:>12.2f}{c['max_abs_diff']:>14.2e}"
        )
    print("speedup fast vs cvxpy_dpp: " + ", ".join(f"{k}: {v:.0f}x" for k, v in speedup.items()))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"cases": rows, "speedup_fast_vs_cvxpy": speedup}, indent=2))


if __name__ == "__main__":
    main()
