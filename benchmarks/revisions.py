"""Two revisions of the project side by side: is the new one slower?

Each round runs a benchmark once with the *before* checkout's code and once with the
*after* one's (the order alternates from round to round, so a machine that speeds up or
slows down during the run does not favour either), each in a fresh process with its own
checkout on ``PYTHONPATH`` and its own copy of the benchmark script (a benchmark of the old
revision imports the old modules). The numbers are the benchmarks' own JSON fields; the
table gives their median per revision and after/before (> 1 is faster for a rate, slower
for a time):

* ``env``: the training env of the default task (``make_env``, RL-PID, lya, the attack mix)
  stepped with ``step_and_maybe_reset`` at 16 and 4,096 episodes, steps/s (median of
  ``--env-blocks`` blocks of 200 steps);
* ``ppo``: ``benchmarks/bench_ppo.py``, our PPO's steps/s and SB3's (the ``sb3_numpy``
  variant) in the same process, so their ratio is also compared;
* ``ddpg``: ``benchmarks/bench_ddpg.py``, ours and SB3's DDPG likewise;
* ``sweep``: ``make sweep``'s command (the paper study, joblib on every core) into a
  temporary sweep folder without tracking; its wall time.

    python benchmarks/revisions.py --before /path/to/old/checkout --after . \\
        --what env,ppo,ddpg,sweep --rounds 3 --keep /tmp/sweeps

The sweep (about 15 min per run on 2 cores) runs in the first ``--sweep-rounds`` rounds
only (default 1); ``--keep`` keeps each sweep's report, for ``experiments/compare_kpis.py``.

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

# the env step, written against both layouts of the package (a revision of either imports)
ENV_STEP = """
import json, statistics, sys, time, torch
try:
    from cps_bench.config.schema import load
    from cps_bench.controllers.assembly import make_env
except ImportError:  # the flat layout of the package, before its packages by responsibility
    from cps_bench.config import load
    from cps_bench.assembly import make_env
out, blocks = sys.argv[1], int(sys.argv[2])
if int(sys.argv[3]) > 0:
    torch.set_num_threads(int(sys.argv[3]))
cfg = load(["controller=pid", "reward=lya", "channel=lossy"])
res = {}
for n in (16, 4096):
    torch.manual_seed(0)
    env = make_env(cfg, n, attacks=cfg.train.attacks)
    actions = [env.action_spec.rand() for _ in range(8)]
    state = {"td": env.reset(), "i": 0}
    def step():
        td = state["td"].set("action", actions[state["i"] & 7])
        state["i"] += 1
        _, state["td"] = env.step_and_maybe_reset(td)
    for _ in range(100):
        step()
    times = []
    for _ in range(blocks):
        t0 = time.perf_counter()
        for _ in range(200):
            step()
        times.append((time.perf_counter() - t0) / 200)
    res[f"env{n}_steps_per_s"] = n / statistics.median(times)
open(out, "w").write(json.dumps(res))
"""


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
        argv = [py, "-c", ENV_STEP, str(out), str(args.env_blocks), str(args.threads)]
        _run(checkout, argv, checkout)
        return json.loads(out.read_text())
    if what in ("ppo", "ddpg"):
        sb3 = "sb3_numpy" if what == "ppo" else "sb3_ddpg"
        _run(checkout, [py, str(checkout / f"benchmarks/bench_{what}.py"), "--repeats", "1",
                        "--frames", str(args.frames if what == "ppo" else args.ddpg_frames),
                        "--variants", f"torchrl,{sb3}",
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
    ap.add_argument("--frames", type=int, default=16_384, help="PPO frames (2,048 a batch)")
    ap.add_argument("--ddpg-frames", type=int, default=16_000, help="DDPG frames (320 a batch)")
    ap.add_argument("--env-blocks", type=int, default=15, help="timed blocks of 200 env steps")
    ap.add_argument(
        "--threads", type=int, default=0, help="torch threads of the env step (0: torch's default)"
    )
    ap.add_argument("--sweep-rounds", type=int, default=1, help="rounds that run the sweep")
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
            if w == "sweep" and rnd >= args.sweep_rounds:
                continue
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
        "frames": args.frames, "ddpg_frames": args.ddpg_frames, "what": what, "rows": rows,
        "note": "medians over rounds; the order of the revisions alternates by round",
    }, indent=2) + "\n")  # fmt: skip
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
