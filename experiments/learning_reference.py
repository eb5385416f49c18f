"""The reference learner: the project's PPO and DDPG against stable-baselines3's PPO.

stable-baselines3 PPO at its defaults (``experiments/sb3_adapter.py``: 8 envs through the
gymnasium adapter, 2x64 tanh networks, the study's budget of 96,000 frames, the default
task and reward) is scored by the project's evaluation on the same draws as the study's
runs of the same controller and seed. This script pairs, seed by seed, each trained
configuration of a sweep with the default reward (``<controller>/<algo>/<reward>``) with
SB3's run of that controller and seed: mean of the paired differences of ``all.mse`` and
``all_heldout.mse`` (project − SB3; < 0: the project's learner is better), 95 %
percentile-bootstrap CI, verdict better / worse / undecided. It first checks that both
evaluated the same draws: the fixed controller's ``all.mse`` of SB3's file equals the
sweep's ``<controller>/none`` of that seed.

    python experiments/learning_reference.py multirun/paper/<ts> \\
        --sb3 experiments/results/sb3_adapter.json --out experiments/results/learning_reference.json
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

from cps_bench.report.paired import paired_diff, verdict

METRICS = ("all.mse", "all_heldout.mse")


def seed_kpis(sweep: Path, label: str) -> dict[int, dict[str, float]]:
    """``{seed: {"all.mse": ..}}`` of the seed-set job of ``label`` (``ctrl_algo_reward``) with
    the manual fixed start (not a tuned constant, the canary or the oracle, whose directories
    carry the same label)."""
    from omegaconf import OmegaConf

    out: dict[int, dict[str, float]] = {}
    for job in sorted(sweep.glob(f"*_{label}_s*")):
        for seed_dir in sorted(job.glob("seed_*")):
            f = seed_dir / "eval" / "kpis.csv"
            cfg_file = seed_dir / ".hydra" / "config.yaml"
            if not (f.exists() and cfg_file.exists()):
                continue
            ctrl = OmegaConf.load(cfg_file).controller
            if ctrl.get("tuning", "manual") != "manual" or ctrl.get("oracle", False):
                continue
            rows = {r["scenario"]: r for r in csv.DictReader(f.open(newline=""))}
            out[int(seed_dir.name.split("_")[1])] = {
                m: float(rows[m.split(".")[0]][m.split(".")[1]]) for m in METRICS
            }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweep", type=Path)
    ap.add_argument("--sb3", type=Path, default=Path("experiments/results/sb3_adapter.json"))
    ap.add_argument("--reward", default="lya")
    ap.add_argument("--out", type=Path, default=Path("experiments/results/learning_reference.json"))
    args = ap.parse_args()
    runs = [r for r in json.loads(args.sb3.read_text())["runs"] if r["interface"] == "v1"]
    rows = []
    lines = ["| configuration | vs | seeds | all.mse | all_heldout.mse |", "|---|---|---:|---|---|"]
    for ctrl in sorted({r["controller"] for r in runs}):
        sb3 = {r["seed"]: r["sb3"] for r in runs if r["controller"] == ctrl}
        fixed = {r["seed"]: r["fixed"] for r in runs if r["controller"] == ctrl}
        base = seed_kpis(args.sweep, f"{ctrl}_none_{args.reward}")
        for s, f in fixed.items():  # the same evaluation draws
            if s in base and not math.isclose(f["all.mse"], base[s]["all.mse"], rel_tol=1e-9):
                raise SystemExit(
                    f"{args.sb3}: seed {s} {ctrl} fixed all.mse {f['all.mse']} differs from the "
                    f"sweep's {base[s]['all.mse']}: not the same task or draws"
                )
        for algo in ("ppo", "ddpg"):
            ours = seed_kpis(args.sweep, f"{ctrl}_{algo}_{args.reward}")
            if not ours:
                continue
            row = {"config": f"{ctrl}/{algo}/{args.reward}", "vs": f"sb3_ppo {ctrl}"}
            cells = []
            for m in METRICS:
                a = {s: v[m] for s, v in ours.items()}
                b = {s: v[m] for s, v in sb3.items()}
                d = paired_diff(a, b)
                v = verdict(d, "min") if d.n else "—"
                row[m] = {"n": d.n, "config": d.config_mean, "reference": d.reference_mean,
                          "diff": d.mean, "lo": d.lo, "hi": d.hi, "verdict": v}  # fmt: skip
                rel = 100 * d.mean / d.reference_mean if d.reference_mean else math.nan
                cells.append(
                    f"{d.config_mean:.4f} vs {d.reference_mean:.4f}: {d.mean:+.4f} "
                    f"[{d.lo:+.4f}, {d.hi:+.4f}] ({rel:+.0f} %) **{v}**"
                )
            rows.append(row)
            lines.append(
                f"| `{row['config']}` | SB3 PPO | {row['all.mse']['n']} | "
                + " | ".join(cells)
                + " |"
            )
    print("\n".join(lines))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"sweep": str(args.sweep), "rows": rows}, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
