"""Two processes opening a fresh sqlite tracking store at the same moment, ``--rounds`` times.

Each round starts ``--procs`` processes on a new ``sqlite:///<tmp>/mlflow.db``; they wait for
a common start time, then each opens a :class:`cps_bench.records.tracking.Tracker` (MLflow creates
and migrates the store in whichever process comes first) and logs one metric. A round
succeeds when every process exits 0 and the store holds one FINISHED run per process.
``--no-lock`` replaces :func:`cps_bench.records.tracking.store_lock` by a no-op (the race as it was)::

    python experiments/store_race.py --rounds 10            # 10/10 with the lock
    python experiments/store_race.py --rounds 10 --no-lock  # how often the race crashes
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

REPO = Path(__file__).resolve().parents[1]

CHILD = """
import contextlib, sys, time
from cps_bench.records import tracking
if sys.argv[3] == "no-lock":
    tracking.store_lock = lambda db: contextlib.nullcontext()
start = float(sys.argv[2])
while time.time() < start:
    time.sleep(0.001)
with tracking.Tracker(sys.argv[1], "race", f"p{sys.argv[4]}") as tr:
    tr.log_metrics({"x": 1.0})
"""


def one_round(procs: int, lock: bool, timeout: float = 120.0) -> tuple[bool, str]:
    """``(ok, what went wrong)`` of one round on a fresh store."""
    with tempfile.TemporaryDirectory(prefix="store_race_") as tmp:
        uri = f"sqlite:///{tmp}/mlflow.db"
        start = time.time() + 6.0  # after every interpreter has imported mlflow
        env = {**os.environ, "PYTHONPATH": str(REPO)}
        children = [
            subprocess.Popen(
                [
                    sys.executable,
                    "-c",
                    CHILD,
                    uri,
                    str(start),
                    "lock" if lock else "no-lock",
                    str(i),
                ],
                env=env,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )  # fmt: skip
            for i in range(procs)
        ]
        outs = [c.communicate(timeout=timeout) for c in children]
        failed = [(c.returncode, err.strip().splitlines()[-1:]) for c, (_, err) in
                  zip(children, outs, strict=True) if c.returncode != 0]  # fmt: skip
        if failed:
            return False, f"exit {failed}"
        from mlflow.tracking import MlflowClient

        client = MlflowClient(uri)
        exp = client.get_experiment_by_name("race")
        runs = client.search_runs([exp.experiment_id]) if exp else []
        status = sorted(r.info.status for r in runs)
        if status != ["FINISHED"] * procs:
            return False, f"runs {status}"
        return True, ""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--procs", type=int, default=2)
    ap.add_argument("--no-lock", action="store_true", help="without cps_bench's store lock")
    ap.add_argument("--out", type=Path, default=None, help="write the result as JSON here")
    args = ap.parse_args(argv)
    ok, errors = 0, []
    for i in range(args.rounds):
        good, why = one_round(args.procs, not args.no_lock)
        ok += good
        if not good:
            errors.append(why)
        print(f"round {i + 1}: {'ok' if good else 'FAILED ' + why}", flush=True)
    print(f"{ok}/{args.rounds} rounds succeeded ({args.procs} processes, "
          f"{'no lock' if args.no_lock else 'store lock'})")  # fmt: skip
    if args.out is not None:
        result = {"rounds": args.rounds, "ok": ok, "procs": args.procs,
                  "lock": not args.no_lock, "errors": errors}  # fmt: skip
        args.out.write_text(json.dumps(result, indent=2) + "\n")
    return 0 if ok == args.rounds else 1


if __name__ == "__main__":
    sys.exit(main())
