"""End-to-end PPO env-steps/s: our TorchRL trainer against stable-baselines3's PPO.

Same dynamics (RL-PID, lya reward, lossy channel, attack mix), same settings on every
side: 8 parallel envs, 2048 frames per batch (256 steps per env), 10 epochs, minibatch
64, 2x64 tanh MLPs for actor and critic, lr 3e-4, gamma 0.99, GAE 0.95, clip 0.2, about
50k frames, one torch thread, the episode's time limit terminal. Variants, run side by
side in this process (interleaved per repeat), medians over ``--repeats``:

* ``torchrl``: ours, one batched TorchRL env (``train`` from ``cps_bench.agents``,
  learning-rate annealing off, no intermediate checkpoint);
* ``sb3_numpy``: SB3 on what its user would write, eight ``NumpyRLPIDEnv`` (the same
  dynamics in plain numpy, ``experiments/numpy_env.py``) in a ``DummyVecEnv``: **the fair
  comparison**;
* ``sb3_numpy_vec``: SB3 on one batched numpy ``VecEnv`` (all eight episodes per call);
* ``sb3_adapter``: SB3 on eight ``gymnasium.make("cps_bench/RLPID-v0")`` (batch-1 copies
  of our TorchRL env through the gymnasium adapter) in a ``DummyVecEnv``.

The time is the whole training call (collection + updates).

    python benchmarks/bench_ppo.py --repeats 2 --out benchmarks/results/bench_ppo.json
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks.*, experiments.*
from benchmarks.bench_common import summarise  # noqa: E402
from experiments.numpy_env import PAPER_TASK  # noqa: E402

SETTINGS = {
    "num_envs": 8,
    "frames_per_batch": 2048,
    "epochs": 10,
    "minibatch_size": 64,
    "hidden": [64, 64],
    "total_frames": 49152,  # 24 batches
    "lr": 3e-4,
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "clip_epsilon": 0.2,
    "entropy_coef": 1e-3,
    "critic_coef": 0.5,
    "max_grad_norm": 0.5,
}
VARIANTS = ("torchrl", "sb3_numpy", "sb3_numpy_vec", "sb3_adapter")


def run_torchrl(seed: int, total_frames: int, compile: bool = False) -> tuple[float, float]:
    """Wall and CPU time (s) of ``train`` with :data:`SETTINGS`."""
    from cps_bench.agents.training import train
    from cps_bench.config.schema import load

    s = SETTINGS
    cfg = load(
        [
            "controller=pid",
            "algo=ppo",
            "algo.critic=actor_obs",
            *PAPER_TASK,
            "reward=lya",
            f"seed={seed}",
            f"train.num_envs={s['num_envs']}",
            f"train.total_frames={total_frames}",
            "train.progress=false",
            "train.checkpoint_every=100000",
            f"algo.frames_per_batch={s['frames_per_batch']}",
            f"algo.minibatch_size={s['minibatch_size']}",
            f"algo.epochs={s['epochs']}",
            f"algo.hidden={s['hidden']}",
            f"algo.lr={s['lr']}",
            "algo.anneal_lr=false",
            f"algo.gamma={s['gamma']}",
            f"algo.gae_lambda={s['gae_lambda']}",
            f"algo.clip_epsilon={s['clip_epsilon']}",
            f"algo.entropy_coef={s['entropy_coef']}",
            f"algo.critic_coef={s['critic_coef']}",
            f"algo.max_grad_norm={s['max_grad_norm']}",
            f"algo.compile={str(compile).lower()}",
        ]
    )
    with tempfile.TemporaryDirectory() as d:
        t0, c0 = time.perf_counter(), time.process_time()
        res = train(cfg, job_dir=Path(d))
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
    assert res.frames == total_frames, res.frames
    return dt, dc


def make_sb3_venv(kind: str, seed: int, n: int):
    """The SB3 side's vectorised env: ``numpy`` | ``numpy_vec`` | ``adapter`` (see the top)."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    from cps_bench.config.schema import load
    from experiments.numpy_env import NumpyRLPIDEnv, make_vec_env

    cfg = load(["controller=pid", "reward=lya", f"seed={seed}", *PAPER_TASK])
    if kind == "numpy":
        return DummyVecEnv([(lambda i=i: NumpyRLPIDEnv(cfg, seed=seed + i)) for i in range(n)])
    if kind == "numpy_vec":
        return make_vec_env(cfg, n, seed=seed)
    import gymnasium

    import cps_bench.envs.gym  # noqa: F401  (registers cps_bench/RLPID-v0)

    return DummyVecEnv(
        [
            (
                lambda i=i: gymnasium.make(
                    "cps_bench/RLPID-v0", overrides=[f"seed={seed + i}", *PAPER_TASK]
                )
            )
            for i in range(n)
        ]
    )


def run_sb3(seed: int, total_frames: int, kind: str = "numpy") -> tuple[float, float]:
    """Wall and CPU time (s) of ``PPO.learn`` with :data:`SETTINGS` on the ``kind`` env."""
    from stable_baselines3 import PPO

    s = SETTINGS
    venv = make_sb3_venv(kind, seed, s["num_envs"])
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=s["frames_per_batch"] // s["num_envs"],
        batch_size=s["minibatch_size"],
        n_epochs=s["epochs"],
        learning_rate=s["lr"],
        gamma=s["gamma"],
        gae_lambda=s["gae_lambda"],
        clip_range=s["clip_epsilon"],
        ent_coef=s["entropy_coef"],
        vf_coef=s["critic_coef"],
        max_grad_norm=s["max_grad_norm"],
        policy_kwargs={
            "net_arch": {"pi": s["hidden"], "vf": s["hidden"]},
            "activation_fn": torch.nn.Tanh,
        },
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
    p.add_argument("--compile", action="store_true", help="also time algo.compile=true")
    p.add_argument(
        "--variants",
        default=",".join(VARIANTS),
        help=f"comma-separated subset of {','.join(VARIANTS)}",
    )
    args = p.parse_args()
    variants = [v for v in args.variants.split(",") if v]
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        sys.exit(f"error: --variants={bad[0]} is not allowed: one of {', '.join(VARIANTS)}")
    if args.compile:
        variants.append("torchrl_compile")
    torch.set_num_threads(1)
    frames = args.frames
    times: dict[str, list[tuple[float, float]]] = {v: [] for v in variants}
    for r in range(args.repeats):
        for v in variants:
            if v.startswith("torchrl"):
                times[v].append(run_torchrl(r, frames, compile=v == "torchrl_compile"))
            else:
                times[v].append(run_sb3(r, frames, kind=v.removeprefix("sb3_")))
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
