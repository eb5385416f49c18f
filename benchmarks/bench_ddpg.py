"""End-to-end DDPG env-steps/s: our TorchRL trainer against stable-baselines3's DDPG and TD3.

Same dynamics (RL-PID, lya reward, lossy channel, attack mix), same settings on every
side, taken from ``conf/algo/ddpg.yaml``: 16 parallel envs, 320 frames collected between
updates (20 steps per env), 8 gradient steps of batch 256 after each collection, 4,800
warm-up frames, 2x64 ReLU MLPs for actor and critic, a 200k replay buffer, gamma 0.99,
tau 0.005, Ornstein-Uhlenbeck exploration, one torch thread, the episode's time limit
terminal. Variants, side by side in this process (interleaved per repeat), medians over
``--repeats``:

* ``torchrl``: ours (``train`` from ``cps_bench.agents``, ``algo=ddpg``, no intermediate
  checkpoint);
* ``sb3_ddpg`` / ``sb3_td3``: SB3's DDPG / TD3 (its defaults: two critics, policy delay 2,
  target smoothing) on sixteen ``NumpyRLPIDEnv`` (the same dynamics in plain numpy,
  ``experiments/numpy_env.py``) in a ``DummyVecEnv``: the fair comparison;
* ``sb3_ddpg_vec``: SB3's DDPG on one batched numpy ``VecEnv``.

SB3 uses one learning rate for actor and critic (``1e-4`` here, ours 1e-4 / 3e-4); the
rate does not change the work done. The time is the whole training call.

    python benchmarks/bench_ddpg.py --repeats 2 --out benchmarks/results/bench_ddpg.json
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks.*, experiments.*
from benchmarks.bench_common import summarise  # noqa: E402
from experiments.numpy_env import PAPER_TASK  # noqa: E402

SETTINGS = {
    "num_envs": 16,
    "frames_per_batch": 320,
    "updates_per_batch": 8,
    "batch_size": 256,
    "warmup_frames": 4800,
    "buffer_size": 200_000,
    "hidden": [64, 64],
    "total_frames": 48_000,
    "gamma": 0.99,
    "tau": 0.005,
}
VARIANTS = ("torchrl", "sb3_ddpg", "sb3_td3", "sb3_ddpg_vec")


def run_torchrl(seed: int, total_frames: int) -> tuple[float, float]:
    """Wall and CPU time (s) of ``train`` with :data:`SETTINGS`."""
    from cps_bench.agents.training import train
    from cps_bench.config.schema import load

    s = SETTINGS
    cfg = load(
        [
            "controller=pid",
            "algo=ddpg",
            "algo.critic=actor_obs",
            "algo.obs_norm=stored",  # normalised observations in the buffer, as SB3 stores them
            "algo.obs_norm=stored",
            *PAPER_TASK,
            "reward=lya",
            f"seed={seed}",
            f"train.num_envs={s['num_envs']}",
            f"train.total_frames={total_frames}",
            "train.progress=false",
            "train.checkpoint_every=100000",
            f"algo.frames_per_batch={s['frames_per_batch']}",
            f"algo.updates_per_batch={s['updates_per_batch']}",
            f"algo.batch_size={s['batch_size']}",
            f"algo.warmup_frames={s['warmup_frames']}",
            f"algo.buffer_size={s['buffer_size']}",
            f"algo.hidden={s['hidden']}",
            f"algo.gamma={s['gamma']}",
            f"algo.tau={s['tau']}",
            "algo.checkpoint_buffer=false",
        ]
    )
    with tempfile.TemporaryDirectory() as d:
        t0, c0 = time.perf_counter(), time.process_time()
        res = train(cfg, job_dir=Path(d))
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
    assert res.frames == total_frames, res.frames
    return dt, dc


def run_sb3(seed: int, total_frames: int, kind: str) -> tuple[float, float]:
    """Wall and CPU time (s) of ``DDPG.learn`` / ``TD3.learn`` with :data:`SETTINGS` on the numpy env."""
    from stable_baselines3 import DDPG, TD3
    from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise, VectorizedActionNoise
    from stable_baselines3.common.vec_env import DummyVecEnv

    from cps_bench.config.schema import load
    from experiments.numpy_env import NumpyRLPIDEnv, make_vec_env

    s = SETTINGS
    n = s["num_envs"]
    cfg = load(["controller=pid", "reward=lya", f"seed={seed}", *PAPER_TASK])
    if kind.endswith("_vec"):
        venv = make_vec_env(cfg, n, seed=seed)
    else:
        venv = DummyVecEnv([(lambda i=i: NumpyRLPIDEnv(cfg, seed=seed + i)) for i in range(n)])
    high = venv.action_space.high.astype(float)
    noise = VectorizedActionNoise(
        OrnsteinUhlenbeckActionNoise(np.zeros(3), 0.3 * high, theta=0.15, dt=0.1), n
    )
    algo = TD3 if kind == "td3" else DDPG
    model = algo(
        "MlpPolicy",
        venv,
        learning_rate=1e-4,
        buffer_size=s["buffer_size"],
        learning_starts=s["warmup_frames"],
        batch_size=s["batch_size"],
        tau=s["tau"],
        gamma=s["gamma"],
        train_freq=(s["frames_per_batch"] // n, "step"),
        gradient_steps=s["updates_per_batch"],
        action_noise=noise,
        policy_kwargs={"net_arch": s["hidden"]},
        seed=seed,
        device="cpu",
        verbose=0,
    )
    t0, c0 = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=total_frames)
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    venv.close()
    return dt, dc


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--frames", type=int, default=SETTINGS["total_frames"])
    p.add_argument("--variants", default=",".join(VARIANTS), help=f"subset of {','.join(VARIANTS)}")
    args = p.parse_args()
    variants = [v for v in args.variants.split(",") if v]
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        sys.exit(f"error: --variants={bad[0]} is not allowed: one of {', '.join(VARIANTS)}")
    torch.set_num_threads(1)
    frames = args.frames
    times: dict[str, list[tuple[float, float]]] = {v: [] for v in variants}
    for r in range(args.repeats):
        for v in variants:
            if v == "torchrl":
                times[v].append(run_torchrl(r, frames))
            else:
                times[v].append(run_sb3(r, frames, v.removeprefix("sb3_")))
        print({k: [round(x, 2) for x in v[-1]] for k, v in times.items()}, flush=True)
    out = summarise(times, frames)
    out.update(
        settings={**SETTINGS, "total_frames": frames},
        repeats=args.repeats,
        torch_threads=torch.get_num_threads(),
        python=platform.python_version(),
        torch=torch.__version__,
        machine=platform.machine(),
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))
    print(
        json.dumps({k: v for k, v in out.items() if "steps_per_s" in k or "ratio" in k}, indent=1)
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
