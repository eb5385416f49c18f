"""Does training beat the fixed controller it starts from? A quick check, not the eval suite.

For each (controller, algo, seed): train with the default budget (or the overrides given),
then run the deterministic policy with the training norm frozen on
``make_env(cfg, n, attacks=cfg.eval.scenarios, seed=seed + cfg.eval.seed_offset)`` and
compare the mean over episodes of ``mean_k (r_k - y_k)^2`` (true output) with the same
episodes driven by a zero action (= the fixed controller).

    python experiments/check_learning.py --pairs pid:ppo pid:ddpg --seeds 0 1 2 \\
        --out experiments/results/check_learning.json -- reward=lya
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from cps_bench.assembly import make_env
from cps_bench.config import load
from cps_bench.controllers.base import controller_of
from cps_bench.training import load_policy, train


@torch.no_grad()
def episode_mse(cfg, policy=None, norm_state=None, *, episodes: int = 40, seed: int) -> dict:
    """Mean over episodes of the true-output MSE, overall and per attack scenario."""
    env = make_env(cfg, episodes, attacks=cfg.eval.scenarios, seed=seed)
    wrapper = controller_of(env)
    if norm_state is not None:
        wrapper.norm.load_state_dict(norm_state)
    wrapper.freeze_norm(True)
    td = env.reset()
    err2 = []
    for _ in range(cfg.episode.steps):
        err2.append((td["ref", "r"] - td["plant", "y"]).square())
        if policy is None:
            td["action"] = torch.zeros(env.action_spec.shape)
        else:
            td = policy(td)
        td = env.step(td)["next"]
    mse = torch.stack(err2, -1).mean(-1)
    ids = td["attack", "id"]
    out = {"all": mse.mean().item()}
    for i, name in enumerate(("none", "drift", "noise", "dos", "fdi")):
        if (ids == i).any():
            out[name] = mse[ids == i].mean().item()
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pairs", nargs="+", default=["pid:ppo", "pid:ddpg"])
    p.add_argument("--seeds", nargs="+", type=int, default=[0])
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("overrides", nargs="*")
    args = p.parse_args()
    torch.set_num_threads(1)
    rows = []
    for pair in args.pairs:
        ctrl, algo = pair.split(":")
        for seed in args.seeds:
            cfg = load(
                [
                    f"controller={ctrl}",
                    f"algo={algo}",
                    f"seed={seed}",
                    "train.progress=false",
                    *args.overrides,
                ]
            )
            eval_seed = seed + cfg.eval.seed_offset
            with tempfile.TemporaryDirectory() as d:
                t0 = time.perf_counter()
                res = train(cfg, job_dir=Path(d))
                dt = time.perf_counter() - t0
                policy, norm = load_policy(res.policy_path, cfg)
            fixed = episode_mse(cfg, episodes=args.episodes, seed=eval_seed)
            trained = episode_mse(cfg, policy, norm, episodes=args.episodes, seed=eval_seed)
            row = {
                "controller": ctrl,
                "algo": algo,
                "seed": seed,
                "train_time_s": dt,
                "frames": res.frames,
                "fixed_mse": fixed,
                "trained_mse": trained,
                "final_return": res.curves["train/episode_return"][-1][1],
            }
            rows.append(row)
            print(
                f"{ctrl:4s} {algo:5s} seed={seed} time={dt:6.1f}s "
                f"fixed={fixed['all']:.4f} trained={trained['all']:.4f} "
                f"({100 * (trained['all'] / fixed['all'] - 1):+.1f}%) "
                + " ".join(f"{k}={v:.4f}" for k, v in trained.items() if k != "all"),
                flush=True,
            )
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"overrides": args.overrides, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
