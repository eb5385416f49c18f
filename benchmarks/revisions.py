"""Two revisions of the project side by side: is the new one slower?

Each round runs a benchmark once with the *before* checkout's code and once with the
*after* one's (the order alternates from round to round, so a machine that speeds up or
slows down during the run does not favour either), each in a fresh process with its own
checkout on ``PYTHONPATH`` and its own copy of the benchmark script (a benchmark of the old
revision imports the old modules). The numbers are the benchmarks' own JSON fields; the
table gives their median per revision and after/before (> 1 is faster for a rate, slower
for a time):

* ``env``: ``benchmarks/bench_env.py`` at 16 and 4,096 episodes, the full env's steps/s;
* ``ppo``: ``benchmarks/bench_ppo.py``, our PPO's steps/s and SB3's (the ``sb3_numpy``
  variant) in the same process, so their ratio is also compared;
* ``ddpg``: ``benchmarks/bench_ddpg.py``, ours and SB3's DDPG likewise;
* ``sweep``: ``make sweep``'s command (the paper study, joblib on every core) into a
  temporary sweep folder without tracking; its wall time.

    python benchmarks/revisions.py --before /path/to/old/checkout --after . \\
        --what env,ppo,ddpg --rounds 3 --out benchmarks/results/revisions.json

A git revision is made into a checkout with ``git worktree add <dir> <rev> --detach``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

WHAT = ("env", "ppo", "ddpg", "sweep")


def _run(checkout: Path, argv: list[str], cwd: Path) -> float:
    env = {**os.environ, "PYTHONPATH": str(checkout), "CI": "true", "PYTHONHASHSEED": "0"}
    t0 = time.perf_counter()
    proc = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        sys.exit(f"error: {' '.join(argv[:3])} in {checkout} failed:\n{proc.stderr[-2000:]}")
    return wall


def measure(what: str, checkout: Path, tmp: Path, args) -> dict[str, float]:
    """One run of benchmark ``what`` on ``checkout``: its numbers by name."""
    out = tmp / f"{what}.json"
    py = sys.executable
    if what == "env":
        _run(checkout, [py, str(checkout / "benchmarks/bench_env.py"), "--sizes", "16,4096",
                        "--min-time", str(args.env_min_time), "--rounds", "3",
                        "--out", str(out)], checkout)  # fmt: skip
        rows = json.loads(out.read_text())["rows"]
        return {f"env{r['num_envs']}_steps_per_s": r["full_steps_per_s"] for r in rows}
    if what in ("ppo", "ddpg"):
        sb3 = "sb3_numpy" if what == "ppo" else "sb3_ddpg"
        _run(checkout, [py, str(checkout / f"benchmarks/bench_{what}.py"), "--repeats", "1",
                        "--frames", str(args.frames), "--variants", f"torchrl,{sb3}",
                        "--out", str(out)], checkout)  # fmt: skip
        d = json.loads(out.read_text())
        ours, theirs = d["torchrl_steps_per_s"], d[f"{sb3}_steps_per_s"]
        return {f"{what}_steps_per_s": ours, f"{what}_sb3_steps_per_s": theirs,
                f"{what}_over_sb3": ours / theirs}  # fmt: skip
    if what == "sweep":
        nproc = str(os.cpu_count() or 1)
        wall = _run(checkout, [py, "-m", "cps_bench.run", "-m", "experiment=paper",
                               "hydra/launcher=joblib", f"hydra.launcher.n_jobs={nproc}",
                               "tracking.enabled=false", f"hydra.sweep.dir={tmp / 'sweep'}"],
                    tmp)  # fmt: skip
        if args.keep is not None:  # the report, e.g. for experiments/compare_kpis.py
            import shutil

            dest = args.keep / f"{checkout.name}_{int(time.time())}"
            shutil.copytree(tmp / "sweep" / "report", dest / "report")
        return {"sweep_wall_s": wall}
    raise ValueError(what)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", type=Path, required=True, help="checkout of the old revision")
    ap.add_argument("--after", type=Path, default=Path("."), help="checkout of the new one")
    ap.add_argument("--what", default="env,ppo,ddpg", help=f"comma-separated subset of {WHAT}")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--frames", type=int, default=16_384, help="PPO/DDPG frames per run")
    ap.add_argument("--env-min-time", type=float, default=0.5, help="bench_env's --min-time")
    ap.add_argument("--keep", type=Path, help="copy each sweep's report folder under this one")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/revisions.json"))
    args = ap.parse_args()
    what = [w for w in args.what.split(",") if w]
    bad = [w for w in what if w not in WHAT]
    if bad:
        sys.exit(f"error: --what={bad[0]} is not allowed: one of {', '.join(WHAT)}")
    revs = {"before": args.before.resolve(), "after": args.after.resolve()}
    for name, path in revs.items():
        if not (path / "cps_bench").is_dir():
            sys.exit(f"error: --{name}={path} is not a checkout of the project (no cps_bench/)")
    samples: dict[str, dict[str, list[float]]] = {"before": {}, "after": {}}
    for rnd in range(args.rounds):
        order = ("before", "after") if rnd % 2 == 0 else ("after", "before")
        for w in what:
            for rev in order:
                with tempfile.TemporaryDirectory() as tmp:
                    got = measure(w, revs[rev], Path(tmp), args)
                for k, v in got.items():
                    samples[rev].setdefault(k, []).append(v)
                print(f"round {rnd + 1}/{args.rounds} {w:<5} {rev:<6} "
                      + " ".join(f"{k}={v:.4g}" for k, v in got.items()), flush=True)  # fmt: skip
    rows = []
    print(f"\n{'number':<24} {'before':>12} {'after':>12} {'after/before':>13}")
    for key in samples["before"]:
        b, a = statistics.median(samples["before"][key]), statistics.median(samples["after"][key])
        rows.append({"number": key, "before": b, "after": a, "after_over_before": a / b,
                     "before_samples": samples["before"][key],
                     "after_samples": samples["after"][key]})  # fmt: skip
        print(f"{key:<24} {b:>12.4g} {a:>12.4g} {a / b:>13.3f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({
        "before": str(revs["before"]), "after": str(revs["after"]), "rounds": args.rounds,
        "frames": args.frames, "what": what, "rows": rows,
        "note": "medians over rounds; the order of the revisions alternates by round",
    }, indent=2) + "\n")  # fmt: skip
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
