"""Env step time of two source trees side by side: ``experiments/bench_env.py`` of each, alternated.

Runs ``<tree>/experiments/bench_env.py`` with ``PYTHONPATH=<tree>`` (one torch thread, no
bytecode written, its JSON in a temporary folder), alternating the trees ``--rounds``
times so machine noise hits both alike, and prints per size the median full-env ms per step
(wall and CPU) of each tree and the ratio ``this / base`` (> 1: this tree is slower).

    python experiments/bench_env_ab.py --base /path/to/other/checkout \\
        --out experiments/results/bench_env_ab.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]


def run_tree(tree: Path, sizes: str, min_time: float) -> list[dict]:
    """One run of ``tree``'s bench_env.py; its rows."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.json"
        env = {**os.environ, "PYTHONPATH": str(tree), "PYTHONDONTWRITEBYTECODE": "1"}
        cmd = [sys.executable, str(tree / "experiments" / "bench_env.py")]
        cmd += ["--sizes", sizes, "--min-time", str(min_time), "--threads", "1", "--out", str(out)]
        subprocess.run(cmd, cwd=tmp, env=env, check=True, capture_output=True, text=True)
        return json.loads(out.read_text())["rows"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True, help="the other source tree (e.g. a main checkout)")
    ap.add_argument("--sizes", default="16,256")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--min-time", type=float, default=1.0)
    ap.add_argument("--out", default="experiments/results/bench_env_ab.json")
    args = ap.parse_args()
    trees = {"base": Path(args.base).resolve(), "this": HERE}
    runs: dict[str, list[list[dict]]] = {"base": [], "this": []}
    for r in range(args.rounds):
        for name, tree in trees.items():
            runs[name].append(run_tree(tree, args.sizes, args.min_time))
            print(f"round {r + 1}/{args.rounds}: {name} done", flush=True)
    rows = []
    print(f"{'num_envs':>9} {'base ms':>9} {'this ms':>9} {'this/base':>10} {'cpu this/base':>14}")
    for i, n in enumerate(int(s) for s in args.sizes.split(",")):
        med = {
            name: {
                key: statistics.median(run[i][key] for run in runs[name])
                for key in ("full_ms_per_step", "full_cpu_ms_per_step")
            }
            for name in trees
        }
        ratio = med["this"]["full_ms_per_step"] / med["base"]["full_ms_per_step"]
        cpu = med["this"]["full_cpu_ms_per_step"] / med["base"]["full_cpu_ms_per_step"]
        rows.append(
            {"num_envs": n, **{f"{k}_{m}": v for k, d in med.items() for m, v in d.items()}}
        )
        rows[-1].update(ratio_wall=ratio, ratio_cpu=cpu)
        b, t = med["base"]["full_ms_per_step"], med["this"]["full_ms_per_step"]
        print(f"{n:>9} {b:>9.3f} {t:>9.3f} {ratio:>10.3f} {cpu:>14.3f}")
    result = {
        "what": "full env ms per step, medians over rounds (each a median over timing blocks)",
        "base": str(trees["base"]),
        "rounds": args.rounds,
        "rows": rows,
        "runs": runs,
    }
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
