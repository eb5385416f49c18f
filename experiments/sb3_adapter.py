"""Can another library learn on the gymnasium adapter? stable-baselines3 PPO on
``cps_bench/RLPID-v0`` and ``cps_bench/RLMPC-v0``, scored by our evaluation.

What a new user would try: SB3 PPO with 8 envs (``DummyVecEnv`` of ``gymnasium.make`` of the
registered id, env ``i`` seeded ``seed + i``), 2x64 tanh MLPs for actor and critic, 96,000
frames, otherwise SB3's defaults. The trained policy is then evaluated by
:func:`cps_bench.evaluation.evaluate.evaluate` (in-distribution and held-out scenarios, 16 episodes
each, evaluation seed ``seed + eval.seed_offset``) through the adapter's own
:meth:`~cps_bench.envs.gym.CPSGymEnv.torchrl_policy` (the observation and action maps the
agent trained with; the observation normaliser of env 0, frozen; and, as a user who
re-creates the env gets it, the normaliser of a new env of the id), on the same draws as the
fixed controller (``policy=None``, same config and seed), so ``ratio = mse(SB3) /
mse(fixed)`` is a paired comparison. Besides, :func:`gym_user_eval` measures what a
gymnasium user would: the MSE over 16 seeded episodes of a new env of the id, the agent
against the zero action.

``--interface`` selects the adapter's interface: ``v1`` (the default of ``CPSGymEnv``) or
``v0`` (the one the first measurement used; see ``cps_bench/envs/gym.py``).

    nice -n 10 python experiments/sb3_adapter.py --controllers pid mpc --seeds 0 1 2 \
        --out experiments/results/sb3_adapter.json
    python experiments/sb3_adapter.py --merge a.json b.json --out experiments/results/sb3_adapter.json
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

SETTINGS = {"num_envs": 8, "hidden": [64, 64], "total_frames": 96_000}
ENV_IDS = {"pid": "cps_bench/RLPID-v0", "mpc": "cps_bench/RLMPC-v0"}
KEYS = ("mse", "rei", "iae")


def make_venv(controller: str, seed: int, interface: str, overrides: list[str]):
    import gymnasium
    from stable_baselines3.common.vec_env import DummyVecEnv

    import cps_bench.envs.gym  # noqa: F401  (registers the ids)

    def one(i: int):
        return lambda: gymnasium.make(
            ENV_IDS[controller], overrides=[f"seed={seed + i}", *overrides], interface=interface
        )

    return DummyVecEnv([one(i) for i in range(SETTINGS["num_envs"])])


def train_sb3(controller: str, seed: int, interface: str, overrides: list[str], frames: int):
    """SB3 PPO at its defaults but the network; returns the model, env 0 and timings."""
    from stable_baselines3 import PPO

    venv = make_venv(controller, seed, interface, overrides)
    model = PPO(
        "MlpPolicy",
        venv,
        policy_kwargs={
            "net_arch": {"pi": SETTINGS["hidden"], "vf": SETTINGS["hidden"]},
            "activation_fn": torch.nn.Tanh,
        },
        seed=seed,
        device="cpu",
        verbose=0,
    )
    t0, c0 = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=frames)
    timing = {"train_wall_s": time.perf_counter() - t0, "train_cpu_s": time.process_time() - c0}
    env0 = venv.envs[0].unwrapped
    return model, env0, timing


def new_env(controller: str, seed: int, interface: str, overrides: list[str]):
    """A new env of the id, as a user re-creating it to evaluate gets it."""
    import gymnasium

    import cps_bench.envs.gym  # noqa: F401

    return gymnasium.make(
        ENV_IDS[controller], overrides=[f"seed={seed}", *overrides], interface=interface
    )


def fresh_norm_state(controller: str, seed: int, interface: str, overrides: list[str]) -> dict:
    """The observation normaliser of a new env of the id (before any step)."""
    return new_env(controller, seed, interface, overrides).unwrapped.wrapper.norm.state_dict()


GYM_EVAL_SEED = 1_000_000


def gym_user_eval(env, predict, episodes: int = 16) -> dict[str, float]:
    """What a gymnasium user measures: MSE of ``r - y`` (from ``info``) over ``episodes``
    seeded episodes (``reset(seed=GYM_EVAL_SEED + i)``, the training distribution) of a
    new env of the id, for the agent and for the zero action (the fixed controller)."""
    import numpy as np

    zero = np.zeros(env.action_space.shape, np.float32)
    out = {}
    for name, act in (("sb3", predict), ("fixed", lambda obs: zero)):
        se, n = 0.0, 0
        for i in range(episodes):
            obs, info = env.reset(seed=GYM_EVAL_SEED + i)
            done = False
            while not done:
                obs, _, terminated, truncated, info = env.step(act(obs))
                se += (info["r"] - info["y"]) ** 2
                n += 1
                done = terminated or truncated
        out[name] = se / n
    out["ratio"] = out["sb3"] / out["fixed"]
    return out


def kpis(ev) -> dict:
    rows = {r["scenario"]: r for r in ev.rows}
    return {f"{sc}.{k}": float(rows[sc][k]) for sc in ("all", "all_heldout") for k in KEYS}


def run_one(controller: str, seed: int, interface: str, overrides: list[str], frames: int):
    from cps_bench.config.schema import load
    from cps_bench.evaluation.evaluate import evaluate

    cfg = load([f"controller={controller}", f"seed={seed}", *overrides])
    fixed = kpis(evaluate(cfg))
    fresh = fresh_norm_state(controller, seed, interface, overrides)
    model, env0, timing = train_sb3(controller, seed, interface, overrides, frames)
    policy = env0.torchrl_policy(lambda obs: model.predict(obs, deterministic=True)[0])
    sb3 = kpis(evaluate(cfg, policy=policy, norm_state=env0.wrapper.norm.state_dict()))
    sb3_fresh = kpis(evaluate(cfg, policy=policy, norm_state=fresh))
    user = gym_user_eval(
        new_env(controller, seed, interface, overrides),
        lambda obs: model.predict(obs, deterministic=True)[0],
    )
    out = {
        "controller": controller,
        "seed": seed,
        "interface": interface,
        "fixed": fixed,
        "sb3": sb3,
        "sb3_fresh_env": sb3_fresh,
        "ratio_all_mse": sb3["all.mse"] / fixed["all.mse"],
        "ratio_all_mse_fresh_env": sb3_fresh["all.mse"] / fixed["all.mse"],
        "gym_user_eval": user,
        "ratio_all_heldout_mse": sb3["all_heldout.mse"] / fixed["all_heldout.mse"],
        **timing,
    }
    print(
        f"[sb3] {controller} seed={seed} interface={interface}: all.mse {sb3['all.mse']:.4f} "
        f"vs fixed {fixed['all.mse']:.4f} ({out['ratio_all_mse']:.3f}x), held out "
        f"{out['ratio_all_heldout_mse']:.3f}x; with a new env's normaliser "
        f"{out['ratio_all_mse_fresh_env']:.3f}x; gym-user evaluation {user['ratio']:.3f}x; "
        f"{timing['train_cpu_s']:.0f} CPU s",
        flush=True,
    )
    return out


def _median(values: list) -> float | None:
    values = [v for v in values if v is not None]
    return statistics.median(values) if values else None


def summary(runs: list[dict]) -> dict:
    """Per controller and interface: the medians over seeds (None where not measured)."""
    groups: dict[str, list[dict]] = {}
    for r in runs:
        groups.setdefault(f"{r['controller']}/{r['interface']}", []).append(r)
    return {
        g: {
            "seeds": [r["seed"] for r in rs],
            "ratios_all_mse": [round(r["ratio_all_mse"], 4) for r in rs],
            "median_ratio_all_mse": _median([r["ratio_all_mse"] for r in rs]),
            "median_ratio_all_heldout_mse": _median([r["ratio_all_heldout_mse"] for r in rs]),
            "median_ratio_all_mse_fresh_env": _median(
                [r.get("ratio_all_mse_fresh_env") for r in rs]
            ),
            "median_ratio_gym_user_eval": _median(
                [r["gym_user_eval"]["ratio"] if "gym_user_eval" in r else None for r in rs]
            ),
            "seeds_better_all_mse": sum(r["ratio_all_mse"] < 1 for r in rs),
        }
        for g, rs in groups.items()
    }


def save(args, runs: list[dict]) -> dict:
    out = {
        "summary": summary(runs),
        "runs": runs,
        "settings": {**SETTINGS, "total_frames": args.frames, "overrides": args.override},
        "command": " ".join(sys.argv),
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "torch": torch.__version__,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--controllers", nargs="+", default=["pid", "mpc"], choices=list(ENV_IDS))
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    p.add_argument("--interface", nargs="+", default=["v1"], choices=["v0", "v1"])
    p.add_argument("--frames", type=int, default=SETTINGS["total_frames"])
    p.add_argument("--override", nargs="*", default=[], help="Hydra overrides of the task")
    p.add_argument("--out", type=Path, default=Path("experiments/results/sb3_adapter.json"))
    p.add_argument("--merge", nargs="+", type=Path, help="merge the runs of these result files")
    args = p.parse_args()
    if args.merge:  # runs measured by parallel invocations, into one file
        by_key = {  # a run measured twice: the later file's
            (r["controller"], r["interface"], r["seed"]): r
            for f in args.merge
            for r in json.loads(f.read_text())["runs"]
        }
        out = save(args, [by_key[k] for k in sorted(by_key)])
        print(json.dumps(out["summary"], indent=1))
        return
    torch.set_num_threads(1)
    runs = json.loads(args.out.read_text()).get("runs", []) if args.out.is_file() else []
    for controller in args.controllers:
        for interface in args.interface:
            for seed in args.seeds:
                r = run_one(controller, seed, interface, args.override, args.frames)
                key = (controller, interface, seed)
                runs = [x for x in runs if (x["controller"], x["interface"], x["seed"]) != key]
                out = save(args, [*runs, r])  # after every run: a long job keeps its results
                runs = out["runs"]
    print(json.dumps(out["summary"], indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
