"""Stable-baselines3 PPO on ``cps_bench/RLPID-v0``, scored by the project's evaluation.

The gymnasium adapter (``docs/gym.md``) in a few lines: a vector of ``gymnasium.make``
envs of the registered id (env ``i`` seeded ``seed + i``), SB3's PPO at its defaults but the
rollout length a small budget needs, then :func:`cps_bench.envs.gym.evaluate_agent`: the
evaluation suite (in-distribution and held-out scenarios, the evaluation seeds) on the
agent, on the same draws as the fixed controller it tunes (the SIMC PID, the zero action),
whose KPIs are printed beside it with the relative change.

    python examples/gym_sb3.py                         # 96,000 frames, 16 episodes a scenario
    python examples/gym_sb3.py --frames 512 --episodes 1 --out /tmp/gym_sb3   # seconds

``--out DIR`` writes the agent's ``DIR/sb3/kpis.csv`` and the fixed controller's
``DIR/fixed/kpis.csv`` (the columns of a job's ``eval/kpis.csv``). ``--override`` passes Hydra overrides of the task
to the envs and the evaluation (``--override reward=exp 'eval.heldout=[]'``).
Needs the ``bench`` extra (``pip install -e '.[bench]'``: stable-baselines3).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

ENV_ID = "cps_bench/RLPID-v0"


def make_venv(n_envs: int, seed: int, overrides: list[str]):
    """``n_envs`` envs of :data:`ENV_ID` in SB3's ``DummyVecEnv``, env ``i`` seeded ``seed + i``."""
    import gymnasium
    from stable_baselines3.common.vec_env import DummyVecEnv

    import cps_bench.envs.gym  # noqa: F401  (registers the ids)

    def one(i: int):
        return lambda: gymnasium.make(ENV_ID, overrides=[f"seed={seed + i}", *overrides])

    return DummyVecEnv([one(i) for i in range(n_envs)])


def train(frames: int, n_envs: int, seed: int, overrides: list[str]):
    """SB3 PPO on the vector for ``frames`` frames; returns the model and env 0."""
    import torch
    from stable_baselines3 import PPO

    venv = make_venv(n_envs, seed, overrides)
    n_steps = max(16, min(2048, frames // n_envs))  # SB3's 2048, shorter for a small budget
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=n_steps,
        batch_size=min(64, n_steps * n_envs),
        policy_kwargs={"net_arch": [64, 64], "activation_fn": torch.nn.Tanh},
        seed=seed,
        device="cpu",
        verbose=0,
    )
    model.learn(total_timesteps=frames)
    return model, venv.envs[0]


def compare(agent_rows: list[dict], fixed_rows: list[dict], keys=("mse", "iae", "rei")) -> str:
    """The agent's KPIs beside the fixed controller's, with the relative change."""
    fixed = {r["scenario"]: r for r in fixed_rows}
    head = f"{'scenario':<13}" + "".join(
        f"{f'{k} fixed':>12}{f'{k} SB3':>12}{'change':>9}" for k in keys
    )
    lines = [head]
    for row in agent_rows:
        base = fixed[row["scenario"]]
        cells = [f"{row['scenario']:<13}"]
        for k in keys:
            a, b = float(row[k]), float(base[k])
            change = f"{100 * (a - b) / abs(b):+.1f}%" if b else "n/a"
            cells.append(f"{b:>12.4g}{a:>12.4g}{change:>9}")
        lines.append("".join(cells))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=96_000, help="PPO's training budget in frames")
    p.add_argument("--episodes", type=int, default=16, help="evaluation episodes a scenario")
    p.add_argument("--envs", type=int, default=8, help="envs of the training vector")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--override", nargs="*", default=[], help="Hydra overrides of the task")
    p.add_argument(
        "--out", type=Path, default=None, help="write sb3/kpis.csv and fixed/kpis.csv here"
    )
    args = p.parse_args(argv)
    for flag, value in (
        ("--frames", args.frames),
        ("--episodes", args.episodes),
        ("--envs", args.envs),
    ):
        if value < 1:
            p.error(f"{flag}={value} is not allowed: must be >= 1")

    import torch

    from cps_bench.config.schema import load
    from cps_bench.envs.gym import evaluate_agent
    from cps_bench.evaluation.evaluate import evaluate, format_table, write_kpis

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    model, env0 = train(args.frames, args.envs, args.seed, args.override)
    print(
        f"[gym_sb3] PPO on {ENV_ID}: {args.frames} frames, {args.envs} envs in {time.perf_counter() - t0:.0f} s",
        flush=True,
    )
    ev = evaluate_agent(
        env0, lambda obs: model.predict(obs, deterministic=True)[0], episodes=args.episodes
    )
    cfg = load(
        ["controller=pid", f"seed={args.seed}", *args.override, f"eval.episodes={args.episodes}"]
    )
    fixed = evaluate(cfg)  # the fixed controller the agent tunes, on the same draws
    print(format_table(ev.rows))
    print(f"[gym_sb3] against the fixed controller ({args.episodes} episodes a scenario):")
    print(compare(ev.rows, fixed.rows))
    if args.out is not None:
        paths = write_kpis(ev, args.out / "sb3"), write_kpis(fixed, args.out / "fixed")
        print(f"[gym_sb3] wrote {paths[0]} and {paths[1]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
