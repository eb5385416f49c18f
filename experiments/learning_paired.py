"""Does learning help? Paired table over seeds from one or more sweep directories.

    python experiments/learning_paired.py multirun/learning/<ts> multirun/learning_baselines/<ts> \
        [--label defaults] [more dirs --label literal ...]

Every finished job directory (``eval/kpis.csv`` + ``.hydra/config.yaml``) under the given
sweep directories is keyed by ``(setup, controller[/simc], algo, reward, seed)``; the
setup is the label of the group of directories it came from (``--label`` after them); a
trained configuration is paired with the baselines of its own group only. Each trained configuration is compared, seed by
seed, with its fixed start (``pid/none`` or ``mpc/none``) and with the strongest baseline
of its kind (``pid_simc/none``, ``mpc/none``): same seed, hence the same evaluation draws.
Mean of the paired differences and its 95 % percentile-bootstrap CI
(:func:`cps_bench.report_paired.paired_diff`), verdict better / worse / undecided.
Prints a markdown table and writes ``experiments/results/learning_paired.json``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

from omegaconf import OmegaConf

from cps_bench.report_paired import paired_diff, verdict

METRICS = (("all", "mse"), ("all_heldout", "mse"), ("all", "rei"))
DIRECTION = {"mse": "min", "rei": "max"}
OUT = Path(__file__).resolve().parent / "results" / "learning_paired.json"


def algo_label(algo) -> str:
    """The algorithm's name, with DDPG's variants spelt out: ``ddpg+plain`` without the pull
    toward the zero action (``algo.action_l2=0``), ``ddpg+frozen`` / ``ddpg+stored`` for the
    replay buffer's normalisation other than the default ``sample``."""
    name = algo.name
    if name != "ddpg":
        return name
    if float(algo.get("action_l2", 1.0)) == 0.0:
        name += "+plain"
    if algo.get("obs_norm", "sample") != "sample":
        name += f"+{algo.obs_norm}"
    return name


def read_job(job: Path) -> tuple[tuple, dict] | None:
    kpis, cfg = job / "eval" / "kpis.csv", job / ".hydra" / "config.yaml"
    if not (kpis.exists() and cfg.exists()):
        return None
    c = OmegaConf.load(cfg)
    ctrl = c.controller.name
    if ctrl == "pid" and c.controller.get("tuning", "manual") == "simc":
        ctrl = "pid_simc"
    algo = algo_label(c.algo)
    reward = c.reward.name if algo != "none" else ""
    rows = {}
    with kpis.open(newline="") as f:
        for row in csv.DictReader(f):
            rows[row["scenario"]] = row
    values = {}
    for sc, k in METRICS:
        v = rows.get(sc, {}).get(k)
        values[f"{sc}.{k}"] = float(v) if v not in (None, "") else math.nan
    values["train_time_s"] = float(rows.get("all", {}).get("train_time_s") or math.nan)
    return (ctrl, algo, reward, int(c.seed)), values


def collect(groups: list[tuple[str, list[Path]]]) -> dict:
    """``{(setup, ctrl, algo, reward): {seed: values}}``: a trained run is paired only with
    the baselines of its own group (the same code and evaluation protocol)."""
    out: dict = {}
    for label, dirs in groups:
        for d in dirs:
            for job in sorted(p for p in d.iterdir() if p.is_dir()):
                got = read_job(job)
                if got is None:
                    continue
                (ctrl, algo, reward, seed), values = got
                out.setdefault((label, ctrl, algo, reward), {})[seed] = values
    return out


def table(data: dict) -> list[dict]:
    rows = []
    for (setup, ctrl, algo, reward), jobs in sorted(data.items()):
        if algo == "none":
            continue
        refs = [("fixed start", (setup, ctrl, "none", ""))]
        refs.append(("strongest", (setup, "pid_simc" if ctrl == "pid" else "mpc", "none", "")))
        for name, ref in refs:
            if ref not in data:
                continue
            row = {"setup": setup, "config": f"{ctrl}/{algo}/{reward}", "vs": f"{name} {ref[1]}"}
            for sc, k in METRICS:
                m = f"{sc}.{k}"
                a = {s: v[m] for s, v in jobs.items() if math.isfinite(v[m])}
                b = {s: v[m] for s, v in data[ref].items() if math.isfinite(v[m])}
                diff = paired_diff(a, b)
                row[m] = {
                    "n": diff.n,
                    "config": diff.config_mean,
                    "reference": diff.reference_mean,
                    "diff": diff.mean,
                    "lo": diff.lo,
                    "hi": diff.hi,
                    "verdict": verdict(diff, DIRECTION[k]) if diff.n else "—",
                }
            tt = [v["train_time_s"] for v in jobs.values()]
            row["train_time_s_median"] = sorted(tt)[len(tt) // 2] if tt else math.nan
            rows.append(row)
    return rows


def _cell(c: dict) -> str:
    if not c["n"]:
        return "—"
    rel = 100 * c["diff"] / c["reference"] if c["reference"] else math.nan
    return (
        f"{c['config']:.4f} vs {c['reference']:.4f}: {c['diff']:+.4f} "
        f"[{c['lo']:+.4f}, {c['hi']:+.4f}] ({rel:+.0f} %) **{c['verdict']}**"
    )


def markdown(rows: list[dict]) -> str:
    head = "| setup | configuration | vs | seeds | all.mse | all_heldout.mse | all.rei |"
    lines = [head, "|---|---|---|---:|---|---|---|"]
    for r in rows:
        n = r["all.mse"]["n"]
        cells = [_cell(r[f"{sc}.{k}"]) for sc, k in METRICS]
        lines.append(
            f"| {r['setup']} | `{r['config']}` | `{r['vs']}` | {n} | " + " | ".join(cells) + " |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("items", nargs="+", help="sweep dirs, each group closed by --label NAME")
    args, rest = ap.parse_known_args()
    tokens = args.items + rest
    groups, cur = [], []
    i = 0
    while i < len(tokens):
        if tokens[i] == "--label":
            groups.append((tokens[i + 1], cur))
            cur, i = [], i + 2
        else:
            cur.append(Path(tokens[i]))
            i += 1
    if cur:
        groups.append(("defaults", cur))
    rows = table(collect(groups))
    print(markdown(rows))
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(rows, indent=1) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
