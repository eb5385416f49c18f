"""Training CPU time of S seeds one after the other (``train``) against one seed set (``train_seeds``).

Both sides in this process, side by side (alternating which goes first), one torch thread,
RL-PID with PPO and with DDPG at their default hyper-parameters on a reduced budget
(``--frames`` per seed, default 24,000 = a quarter of the default 96,000). The sequential side is
what the sweep runs today per seed (``train(cfg with seed=k)``); the set side is one
``train_seeds(cfg, seeds)``: one env of ``S x train.num_envs`` episodes, the stacked learner.
Each side is timed around the whole call (the envs and learners built, training, the
``policy.pt`` files written): CPU seconds of this process (``time.process_time``) and wall
seconds; medians over ``--repeats``. Process start, imports and evaluation are not in
either side (the sweep pays them per job; a set pays them once).

The grouped env is ``make_train_env(cfg, seeds=seeds)`` (group ``k`` draws what seed ``k``'s
own env draws); on a version without it, a stand-in of the same size (``make_env`` with
``S x num_envs`` episodes and one shared observation norm), named in the JSON.

    python experiments/bench_seed_train.py --out experiments/results/bench_seed_train.json
"""

from __future__ import annotations

import dataclasses
import inspect
import sys
import tempfile
from pathlib import Path

from torchrl.envs import RewardSum

from cps_bench.agents.privileged import PrivilegedInfo, is_privileged
from cps_bench.assembly import make_env
from cps_bench.config import load
from cps_bench.scenarios import training_config
from cps_bench.training import make_train_env, train, train_seeds

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.bench_common import medians, seed_train_main, timed  # noqa: E402


def grouped_env(cfg, seeds: list[int]):
    """``(make_env, name)``: the grouped training env, or the stand-in of the same size."""
    if "seeds" in inspect.signature(make_train_env).parameters:
        return (lambda: make_train_env(cfg, seeds=seeds)), "make_train_env(cfg, seeds)"

    def stand_in():
        n = len(seeds) * cfg.train.num_envs
        env = make_env(training_config(cfg), n, attacks=cfg.train.attacks, seed=seeds[0])
        if is_privileged(cfg.algo):
            env.append_transform(PrivilegedInfo(n))
        env.append_transform(RewardSum())
        return env

    return stand_in, "stand-in (make_env with S x num_envs episodes, one shared norm)"


def sequential(cfg, seeds: list[int], root: Path) -> None:
    for s in seeds:
        train(dataclasses.replace(cfg, seed=s), job_dir=root / f"seq_{s}")


def seed_set(cfg, seeds: list[int], root: Path, make) -> None:
    train_seeds(cfg, seeds, [root / f"set_{s}" for s in seeds], make_env=make)


def bench(algo: str, frames: int, seeds: list[int], repeats: int) -> dict:
    cfg = load(["controller=pid", f"algo={algo}", f"train.total_frames={frames}"])
    cfg.train.progress = False
    make, env_name = grouped_env(cfg, seeds)
    times: dict[str, list[tuple[float, float]]] = {"sequential": [], "seed_set": []}
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(repeats):
            root = Path(tmp) / f"r{rep}"
            sides = [
                ("sequential", lambda r=root: sequential(cfg, seeds, r)),
                ("seed_set", lambda r=root: seed_set(cfg, seeds, r, make)),
            ]
            for name, fn in sides if rep % 2 == 0 else sides[::-1]:
                times[name].append(timed(fn))
                print(f"  {algo} rep {rep} {name}: cpu {times[name][-1][0]:.1f} s", flush=True)
    med = medians(times)
    return {
        "algo": algo,
        "controller": "pid",
        "frames_per_seed": frames,
        "grouped_env": env_name,
        **med,
        "cpu_speedup": med["sequential"]["cpu_s"] / med["seed_set"]["cpu_s"],
        "wall_speedup": med["sequential"]["wall_s"] / med["seed_set"]["wall_s"],
    }


def main() -> None:
    seed_train_main(__doc__, bench, repeats=3)


if __name__ == "__main__":
    main()
