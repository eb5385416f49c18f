"""A stratified random sample of mutmut's mutants, and the survival rate it estimates.

The core has several thousand mutants; running all of them takes many hours on two cores.
This script draws the same number of mutants from every module (with a fixed seed), so
``mutmut run <names>`` checks only those, and estimates each module's and the whole core's
survival rate with a 95 % interval:

    python experiments/mutation_sample.py generate                 # mutants/ without running tests
    python experiments/mutation_sample.py sample --per-module 20 > experiments/results/mutation_sample.txt
    mutmut run $(cat experiments/results/mutation_sample.txt)
    python experiments/mutation_sample.py score experiments/results/mutation_sample.txt

A mutant counts as *surviving* when its tests pass or when no test reaches it; mutants
listed as equivalent in ``docs/mutation.md`` are left out of the rate. Per module: the
Wilson interval of the sampled proportion; the core: the stratified estimate
``Σ_h (N_h / N) p_h`` with its normal interval (finite-population corrected).
"""

from __future__ import annotations

import argparse
import json
import math
import random
import re
import sys
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
Z95 = 1.959963984540054


def all_mutants(mutants: Path) -> dict[str, list[str]]:
    """``{module path: [mutant names]}`` from mutmut's ``mutants/**/*.py.meta``."""
    out = {}
    for meta in sorted(mutants.rglob("*.py.meta")):
        names = sorted(json.loads(meta.read_text())["exit_code_by_key"])
        if names:
            out[str(meta.relative_to(mutants)).removesuffix(".meta")] = names
    return out


def exit_codes(mutants: Path) -> dict[str, int | None]:
    codes = {}
    for meta in mutants.rglob("*.py.meta"):
        codes.update(json.loads(meta.read_text())["exit_code_by_key"])
    return codes


def sample(by_module: dict[str, list[str]], per_module: int, seed: int) -> list[str]:
    """``per_module`` names drawn without replacement from each module (all of a smaller one)."""
    rng = random.Random(seed)
    picked = []
    for module in sorted(by_module):
        names = by_module[module]
        picked += sorted(rng.sample(names, min(per_module, len(names))))
    return picked


def wilson(k: float, n: float) -> tuple[float, float]:
    """95 % Wilson interval of a proportion ``k / n`` (``n`` may be an effective size)."""
    if n == 0:
        return (math.nan, math.nan)
    p, z2 = k / n, Z95**2
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = Z95 * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def score(
    names: list[str], mutants: Path, equivalent: set[str], new_kills: set[str] = frozenset()
) -> dict:
    """Per-module and stratified core survival rates of the sampled ``names``.

    ``new_kills``: survivors that a test written after the run kills (checked with mutmut's
    trampoline, ``MUTANT_UNDER_TEST=<name> pytest <test>``; listed in docs/mutation.md).
    """
    from mutmut.stats import status_by_exit_code

    by_module = all_mutants(mutants)
    module_of = {n: m for m, ns in by_module.items() for n in ns}
    codes = exit_codes(mutants)
    strata: dict[str, Counter] = {}
    for name in names:
        status = status_by_exit_code[codes.get(name)]
        if name in equivalent:
            status = "equivalent"
        elif name in new_kills and status in ("survived", "no tests"):
            status = "killed"
        strata.setdefault(module_of[name], Counter())[status] += 1

    def checked(st: Counter) -> int:
        return sum(v for k, v in st.items() if k not in ("not checked", "equivalent"))

    # the core estimate covers the modules with at least one checked mutant
    rows, total = [], sum(len(by_module[m]) for m, st in strata.items() if checked(st))
    est, var, w2n = 0.0, 0.0, 0.0
    for module, st in sorted(strata.items()):
        killed = st["killed"] + st["timeout"]
        live = st["survived"] + st["no tests"] + st["suspicious"]
        n, big_n = killed + live, len(by_module[module])
        p = live / n if n else math.nan
        lo, hi = wilson(live, n)
        rows.append(
            {
                "module": module,
                "mutants": big_n,
                "sampled": sum(st.values()),
                "not_checked": st["not checked"],
                "killed": killed,
                "surviving": live,
                "no_tests": st["no tests"],
                "equivalent": st["equivalent"],
                "survival_pct": round(100 * p, 1) if n else None,
                "ci_pct": [round(100 * lo, 1), round(100 * hi, 1)] if n else None,
            }
        )
        if n:
            w = big_n / total
            est += w * p
            fpc = (big_n - n) / (big_n - 1) if big_n > 1 else 0.0
            var += w * w * p * (1 - p) / n * fpc
            w2n += w * w / n
    half = Z95 * math.sqrt(var)
    # the normal interval collapses to a point when no checked mutant survives; the Wilson
    # interval on Kish's effective sample size 1 / sum(w_h^2 / n_h) does not
    n_eff = 1.0 / w2n if w2n else 0.0
    lo_w, hi_w = wilson(est * n_eff, n_eff)
    uncovered = [r["module"] for r in rows if not r["ci_pct"]]
    core = {
        "checked": sum(r["killed"] + r["surviving"] for r in rows),
        "uncovered_modules": uncovered,
        "survival_pct": round(100 * est, 1),
        "ci_pct": [round(100 * max(0.0, est - half), 1), round(100 * min(1.0, est + half), 1)],
        "n_eff": round(n_eff, 1),
        "wilson_eff_pct": [round(100 * lo_w, 1), round(100 * hi_w, 1)] if n_eff else None,
        "mutants": total,
        "sampled": len(names),
    }
    return {"modules": rows, "core": core}


def _equivalent(doc: Path) -> set[str]:
    sys.path.insert(0, str(ROOT / "experiments"))
    from mutation_scores import equivalent_names

    return equivalent_names(doc)


def _new_kills(doc: Path) -> set[str]:
    """Mutant names on the lines ``* `<name>` — killed by tests/...`` of ``doc``."""
    if not doc.exists():
        return set()
    pat = re.compile(r"`(cps_bench\.[^`]+__mutmut_\d+)` — killed by tests/")
    return {m.group(1) for line in doc.read_text().splitlines() if (m := pat.search(line))}


def generate() -> None:
    """Let mutmut write ``mutants/`` (copies and mutated functions) without running any test."""
    import mutmut.__main__ as mm

    mm.set_mutant_under_test("mutant_generation")
    Path("mutants").mkdir(exist_ok=True)
    mm.copy_src_dir()
    mm.copy_also_copy_files()
    mm.setup_source_paths()
    mm.store_lines_covered_by_tests()
    stats = mm.create_mutants(2)
    print(f"{stats.mutated} files mutated", file=sys.stderr)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("generate", help="write mutants/ without running tests")
    s = sub.add_parser("sample", help="print a stratified sample of mutant names")
    s.add_argument("--per-module", type=int, default=20)
    s.add_argument("--seed", type=int, default=0)
    c = sub.add_parser("score", help="survival rates of a sample after mutmut ran it")
    c.add_argument("names", type=Path, help="file with one mutant name per line")
    c.add_argument("--out", type=Path, default=ROOT / "experiments/results/mutation_sample.json")
    for p in (s, c):
        p.add_argument("--mutants", type=Path, default=ROOT / "mutants")
    c.add_argument("--doc", type=Path, default=ROOT / "docs" / "mutation.md")
    args = ap.parse_args()
    if args.cmd == "generate":
        generate()
    elif args.cmd == "sample":
        print("\n".join(sample(all_mutants(args.mutants), args.per_module, args.seed)))
    else:
        names = [n for n in args.names.read_text().split() if n]
        res = score(names, args.mutants, _equivalent(args.doc), _new_kills(args.doc))
        print(
            "| module | mutants | sampled | killed | surviving (no test) | equivalent | survival [95 % CI] |"
        )
        print("|---|---:|---:|---:|---:|---:|---|")
        for r in res["modules"]:
            ci = r["ci_pct"]
            rate = f"{r['survival_pct']} % [{ci[0]}, {ci[1]}]" if ci else "—"
            print(
                f"| `{r['module']}` | {r['mutants']} | {r['sampled']} | {r['killed']} | "
                f"{r['surviving']} ({r['no_tests']}) | {r['equivalent']} | {rate} |"
            )
        core = res["core"]
        print(
            f"\ncore (stratified over the modules with a checked mutant; {core['checked']} "
            f"checked of {core['sampled']} sampled): {core['survival_pct']} % surviving "
            f"[{core['ci_pct'][0]}, {core['ci_pct'][1]}] (normal); Wilson on the effective "
            f"sample size {core['n_eff']}: {core['wilson_eff_pct']}"
        )
        if core["uncovered_modules"]:
            print(
                "not covered (no sampled mutant checked): " + ", ".join(core["uncovered_modules"])
            )
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
