"""A subset of the paper sweep, two source trees side by side: the time of a change.

Runs the same small multirun (by default RL-PID with PPO, DDPG and the fixed PID, seeds
0-4, 16 evaluation episodes per scenario, the joblib launcher on 2 workers: 15 of the
paper study's 105 jobs) once with each source tree, alternating (``--rounds``), in one
session so both meet the same machine load. Each run's wall time is measured around the
whole ``python -m cps_bench.run -m`` (report included); the jobs' own times come from the
sweep's ``report/sweep_summary.json``.

With ``--reference <paper sweep dir>`` it extrapolates to the full study: each reference
job's wall time scaled by the measured new/old ratio of its kind (controller and
algorithm, ``pid_ppo``; the algorithm's over the measured controllers for a controller not
measured), summed, divided by the reference sweep's parallel efficiency (job time / wall).
``--reference-side new`` reads the reference as a sweep of the new tree and estimates the
old tree's time. ``--new-seed-sets`` runs the new tree's seeds of a configuration as one
seed set (``seeds=[0,1,2,3,4]``), the old tree's as one job per seed.

    git archive main | tar -x -C /tmp/old        # the tree before the change
    python experiments/sweep_subset.py --old /tmp/old --new . \
        --reference multirun/paper/<date_time> --out experiments/results/sweep_subset.json
    python experiments/sweep_subset.py --old /tmp/old --new . --new-seed-sets \
        --controller pid,mpc --reference multirun/paper/<date_time> --reference-side new \
        --out experiments/results/sweep_subset_sets.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def run_tree(tree: Path, label: str, work: Path, args) -> dict:
    """One multirun with the sources of ``tree``; its wall time and per-job times."""
    sweep = work / label
    sets = label.startswith("new") and args.new_seed_sets
    seeds = f"seeds=[{args.seeds}]" if sets else f"seed={args.seeds}"
    cmd = [
        sys.executable, "-m", "cps_bench.run", "-m",
        f"controller={args.controller}", f"algo={args.algos}", seeds,
        f"eval.episodes={args.episodes}", "hydra/launcher=joblib",
        f"hydra.launcher.n_jobs={args.n_jobs}", f"hydra.sweep.dir={sweep}",
        f"tracking.uri=sqlite:///{sweep}/mlruns/mlflow.db", "tracking.experiment=subset",
        *args.overrides,
    ]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(tree), "PYTHONDONTWRITEBYTECODE": "1",
           "PYTHONHASHSEED": "0"}  # fmt: skip
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    (work / f"{label}.log").write_text(proc.stdout + proc.stderr)
    summary = json.loads((sweep / "report" / "sweep_summary.json").read_text())
    jobs = [j for j in summary["jobs"] if not j.get("failed")]
    by_kind: dict[str, float] = {}
    for j in jobs:
        kind = kind_of(j["job"])
        by_kind[kind] = by_kind.get(kind, 0.0) + j["wall_time_s"]
    return {"label": label, "tree": str(tree), "returncode": proc.returncode, "wall_s": wall,
            "jobs": len(jobs), "failed": len(summary["jobs"]) - len(jobs),
            "job_time_s": sum(j["wall_time_s"] for j in jobs), "job_time_by_kind_s": by_kind,
            "train_time_s": sum(j.get("train_time_s", 0.0) for j in jobs),
            "eval_time_s": sum(j.get("eval_time_s", 0.0) for j in jobs)}  # fmt: skip


def kind_of(job: str) -> str:
    """``pid_ppo`` for ``3_pid_ppo_lya_s0`` and for ``3_pid_ppo_lya_s0-4/seed_0``."""
    return "_".join(job.split("_")[1:3])


def extrapolate(reference: Path, ratio: dict[str, float]) -> dict:
    """The reference sweep's job times scaled by ``ratio`` per kind; the wall time at its
    parallel efficiency."""
    summary = json.loads((reference / "report" / "sweep_summary.json").read_text())
    jobs = [j for j in summary["jobs"] if not j.get("failed")]
    ref_total = sum(j["wall_time_s"] for j in jobs)

    def scale(job: str) -> float:  # the controller's and algorithm's ratio, else the algorithm's
        kind = kind_of(job)
        return ratio.get(kind, ratio.get(kind.split("_")[-1], 1.0))

    est_total = sum(j["wall_time_s"] * scale(j["job"]) for j in jobs)
    eff = ref_total / summary["wall_time_s"]
    return {"reference_wall_s": summary["wall_time_s"], "reference_job_time_s": ref_total,
            "parallel_efficiency": eff, "estimated_job_time_s": est_total,
            "estimated_wall_s": est_total / eff}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", type=Path, required=True, help="source tree before the change")
    ap.add_argument("--new", type=Path, required=True, help="source tree after the change")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--reference", type=Path, default=None, help="a finished paper sweep dir")
    ap.add_argument(
        "--reference-side",
        choices=("old", "new"),
        default="old",
        help="which tree ran the reference sweep (new: estimate the old one's time)",
    )
    ap.add_argument("--rounds", type=int, default=1, help="old/new pairs, alternating")
    ap.add_argument("--first", choices=("old", "new"), default="old", help="side of round 0")
    ap.add_argument("--controller", default="pid")
    ap.add_argument("--algos", default="none,ppo,ddpg")
    ap.add_argument("--seeds", default="0,1,2,3,4")
    ap.add_argument(
        "--new-seed-sets",
        action="store_true",
        help="the new tree runs each configuration's seeds as one seed set",
    )
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--n-jobs", type=int, default=2)
    ap.add_argument("overrides", nargs="*", help="more overrides for both runs")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="sweep_subset_"))
    runs = []
    for r in range(args.rounds):
        order = [("old", args.old), ("new", args.new)]
        if args.first == "new":
            order.reverse()
        for label, tree in order if r % 2 == 0 else order[::-1]:
            res = run_tree(tree.resolve(), f"{label}{r}", work, args)
            res["side"] = label
            runs.append(res)
            print(json.dumps(res), flush=True)
    kinds = sorted({k for r in runs for k in r["job_time_by_kind_s"]})

    def total(side: str, key: str, kind: str | None = None) -> float:
        rs = [r for r in runs if r["side"] == side]
        if kind is None:
            return sum(r[key] for r in rs)
        return sum(r["job_time_by_kind_s"].get(kind, 0.0) for r in rs)

    ratio = {k: total("new", "", k) / total("old", "", k) for k in kinds}
    for algo in sorted({k.split("_")[-1] for k in kinds}):  # per algorithm, over controllers
        ks = [k for k in kinds if k.split("_")[-1] == algo]
        ratio[algo] = sum(total("new", "", k) for k in ks) / sum(total("old", "", k) for k in ks)
    out = {
        "command_overrides": args.overrides,
        "runs": runs,
        "new_over_old_job_time_by_kind": ratio,
        "new_over_old_job_time": total("new", "job_time_s") / total("old", "job_time_s"),
        "new_over_old_wall": total("new", "wall_s") / total("old", "wall_s"),
        "load_average": os.getloadavg(),
    }
    if args.reference is not None:
        scale = ratio if args.reference_side == "old" else {k: 1 / v for k, v in ratio.items()}
        out["extrapolated"] = {"reference_side": args.reference_side,
                               **extrapolate(args.reference, scale)}  # fmt: skip
    print(json.dumps({k: v for k, v in out.items() if k != "runs"}, indent=2))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
