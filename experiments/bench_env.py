"""Env-steps/s of ``make_env``'s environment against a plain numpy kernel and a raw torch step.

The full environment (LPV plant → lossy channel → attack mix → RL-PID wrapper → lya
reward) is stepped with random actions through ``step_and_maybe_reset``. Beside it, in
the same process and interleaved:

* ``numpy``: ``experiments/numpy_env.py``'s ``CPSKernel``, the same arithmetic written as
  plain numpy (float64, draws per step), what a user without TorchRL would write; the
  comparison the environment is measured against;
* ``raw``: one torch function calling the very same component computations
  (``CPSChannel.measure``, ``Attack.corrupt``, ``pid_law``, ``perf_reward``, the running
  normaliser) on plain tensors, without TensorDicts or TorchRL's step machinery.

The table gives the median over timing blocks, the full env's speed over the numpy
kernel's (``full/numpy``, ≥ 1 is faster) and its time per step over the raw step's; the
JSON also has the CPU time per step (``time.process_time``), which a loaded machine
inflates less than the wall time (with one torch thread the two agree on an idle one).

    python experiments/bench_env.py --out experiments/results/bench_env.json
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

from cps_bench.assembly import make_env
from cps_bench.config import load
from cps_bench.controllers.pid import pid_law
from cps_bench.envs.rewards import perf_reward, terminal_reward

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.numpy_env import PAPER_TASK, CPSKernel  # noqa: E402


def make_raw_step(env):
    """One raw torch function that performs the same step as ``env`` on the same objects."""
    plant = env.base_env
    channel, attack, ctrl, reward = list(env.transform)
    pc, rc, cc = plant.cfg, reward.cfg, ctrl.cfg
    N = plant.n_steps
    Ts, K = pc.Ts, pc.K

    def step(action: torch.Tensor, y_meas: torch.Tensor):
        # controller (inverse path): gains, PID law on the measurement
        cs = ctrl.st  # the wrapper's state buffers
        k = plant.st.k
        r = plant.r_table.index_select(0, k)
        e = r - y_meas
        cs.params = torch.clamp(cs.params + action, ctrl.param_low, ctrl.param_high)
        u, cs.integ, cs.deriv = pid_law(
            e,
            cs.e_prev,
            cs.integ,
            cs.deriv,
            cs.params,
            Ts=Ts,
            alpha_d=cc.alpha_d,
            i_max=cc.i_max,
            u_min=pc.u_min,
            u_max=pc.u_max,
        )
        cs.e_prev = e
        cs.u_prev, cs.u = cs.u, u
        # plant
        tau = plant.tau_at(k)
        u_sat = u.clamp(pc.u_min, pc.u_max)
        plant.st.x = (1.0 - Ts / tau) * plant.st.x + (Ts * K / tau) * u_sat
        plant.st.k = k = k + 1
        done = k >= N
        # channel and attack (measurement path)
        y_next = channel.measure(k, plant.st.x)
        y_next, active = attack.corrupt(k, y_next)
        # observation
        kk = k.clamp(max=N)
        r_next = plant.r_table.index_select(0, kk)
        obs = ctrl.observation(y_next, r_next, plant.s_table.index_select(0, kk))
        # reward
        e_next = r_next - y_next
        integ = (reward.st.integ + e_next * Ts).clamp(-rc.i_max, rc.i_max)
        rew = perf_reward(rc.name, e_next, e, integ, reward.st.integ, rc)
        rew = rew - rc.beta_du * (u - reward.st.u_prev).abs() - rc.gamma_u * u * u
        if bool(done.any()):
            rew = torch.where(done, rew + terminal_reward(e_next, rc), rew)
        reward.st.integ, reward.st.u_prev = integ, u
        if bool(done.any()):  # all episodes have the same length: reset together
            plant.st.k = torch.zeros_like(plant.st.k)
            plant.st.x = torch.zeros_like(plant.st.x)
        return obs, rew, y_next

    return step


def time_blocks(fn, n_steps: int, blocks: int) -> list[tuple[float, float]]:
    """``(wall, CPU)`` seconds per call of ``fn``, one pair per block of ``n_steps`` calls."""
    out = []
    for _ in range(blocks):
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(n_steps):
            fn()
        out.append(((time.perf_counter() - t0) / n_steps, (time.process_time() - c0) / n_steps))
    return out


def bench(num_envs: int, min_time: float, cfg) -> dict:
    torch.manual_seed(0)
    env = make_env(cfg, num_envs, attacks=cfg.train.attacks)
    actions = [env.action_spec.rand() for _ in range(8)]
    td = env.reset()
    i = 0

    def full():
        nonlocal td, i
        td.set("action", actions[i & 7])
        i += 1
        _, td = env.step_and_maybe_reset(td)

    raw_env = make_env(cfg, num_envs, attacks=cfg.train.attacks)
    raw_env.reset()
    raw = make_raw_step(raw_env)
    state = {"y": raw_env.transform[0].st.last_val.clone()}
    j = 0

    def raw_fn():
        nonlocal j
        _, _, state["y"] = raw(actions[j & 7], state["y"])
        j += 1

    kern = CPSKernel(cfg, num_envs, list(cfg.train.attacks))
    kern.reset()
    np_actions = [a.numpy().astype(float) for a in actions]
    m = 0

    def np_fn():
        nonlocal m
        _, _, last = kern.step(np_actions[m & 7])
        m += 1
        if last:
            kern.reset()

    for f in (full, raw_fn, np_fn):  # warm-up
        for _ in range(20):
            f()
    t0 = time.perf_counter()
    full()
    per = max(time.perf_counter() - t0, 1e-6)
    n_steps = max(5, min(2000, int(min_time / 5 / per)))
    full_t, raw_t, np_t = [], [], []
    for _ in range(5):  # interleave so machine noise hits all alike
        full_t += time_blocks(full, n_steps, 1)
        raw_t += time_blocks(raw_fn, n_steps, 1)
        np_t += time_blocks(np_fn, n_steps, 1)
    f_med, r_med, n_med = (statistics.median(w for w, _ in t) for t in (full_t, raw_t, np_t))
    f_cpu, r_cpu, n_cpu = (statistics.median(c for _, c in t) for t in (full_t, raw_t, np_t))
    return {
        "full_cpu_ms_per_step": f_cpu * 1e3,
        "numpy_cpu_ms_per_step": n_cpu * 1e3,
        "raw_cpu_ms_per_step": r_cpu * 1e3,
        "full_over_numpy_speed_cpu": n_cpu / f_cpu,
        "num_envs": num_envs,
        "full_steps_per_s": num_envs / f_med,
        "numpy_steps_per_s": num_envs / n_med,
        "raw_steps_per_s": num_envs / r_med,
        "full_ms_per_step": f_med * 1e3,
        "numpy_ms_per_step": n_med * 1e3,
        "raw_ms_per_step": r_med * 1e3,
        "full_over_numpy_speed": n_med / f_med,
        "overhead_ratio": f_med / r_med,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="experiments/results/bench_env.json")
    ap.add_argument("--sizes", default="16,4096")
    ap.add_argument("--min-time", type=float, default=1.0, help="seconds per variant and size")
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = load(["controller=pid", "reward=lya", "channel=lossy", *PAPER_TASK])
    rows = []
    print(
        f"{'num_envs':>9} {'full steps/s':>14} {'numpy steps/s':>14} {'raw steps/s':>14}"
        f" {'full ms':>9} {'numpy ms':>9} {'full/numpy':>11} {'full/raw t':>11}"
    )
    for n in [int(s) for s in args.sizes.split(",")]:
        row = bench(n, args.min_time, cfg)
        rows.append(row)
        print(
            f"{n:>9} {row['full_steps_per_s']:>14,.0f} {row['numpy_steps_per_s']:>14,.0f}"
            f" {row['raw_steps_per_s']:>14,.0f} {row['full_ms_per_step']:>9.3f}"
            f" {row['numpy_ms_per_step']:>9.3f} {row['full_over_numpy_speed']:>11.2f}"
            f" {row['overhead_ratio']:>11.2f}",
            flush=True,
        )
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
