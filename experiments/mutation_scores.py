"""Mutation score per module from a ``make mutate`` run (mutmut 3's ``mutants/*.meta``).

Score = killed (incl. timeouts) / (checked - equivalent), where ``equivalent`` are the
surviving mutants listed as equivalent in docs/mutation.md (lines ``* `<mutant name>` —``).
Modules with unchecked mutants are reported with what was checked.

    python experiments/mutation_scores.py [--out experiments/results/mutation.json]
"""

from __future__ import annotations

import argparse
import json
import re
from collections import Counter
from pathlib import Path

from mutmut.stats import status_by_exit_code

ROOT = Path(__file__).resolve().parents[1]


def equivalent_names(doc: Path) -> set[str]:
    """Mutant names listed under the "## Equivalent" heading of docs/mutation.md."""
    if not doc.exists():
        return set()
    names, on = set(), False
    for line in doc.read_text().splitlines():
        if line.startswith("#"):
            on = line.lower().startswith("## equivalent")
        elif on:
            names.update(re.findall(r"`(cps_bench\.[^`]+__mutmut_\d+)`", line))
    return names


def scores(mutants: Path, equivalent: set[str]) -> list[dict]:
    rows = []
    for meta in sorted(mutants.rglob("*.py.meta")):
        codes = json.loads(meta.read_text())["exit_code_by_key"]
        if not codes:
            continue
        status = Counter()
        eq = 0
        for name, code in codes.items():
            s = status_by_exit_code[code]
            if s == "survived" and name in equivalent:
                eq += 1
                s = "equivalent"
            status[s] += 1
        checked = sum(v for k, v in status.items() if k != "not checked")
        if checked == 0:
            continue
        killed = status["killed"] + status["timeout"]
        live = status["survived"] + status["suspicious"]
        denom = killed + live
        rows.append(
            {
                "module": str(meta.relative_to(mutants)).removesuffix(".meta"),
                "mutants": len(codes),
                "checked": checked,
                "killed": killed,
                "survived": status["survived"],
                "equivalent": eq,
                "no_tests": status["no tests"],
                "suspicious": status["suspicious"],
                "score_pct": round(100.0 * killed / denom, 1) if denom else None,
            }
        )
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mutants", type=Path, default=ROOT / "mutants")
    p.add_argument("--doc", type=Path, default=ROOT / "docs" / "mutation.md")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    rows = scores(args.mutants, equivalent_names(args.doc))
    head = (
        "module",
        "mutants",
        "checked",
        "killed",
        "survived",
        "equivalent",
        "no_tests",
        "score_pct",
    )
    print(" | ".join(head))
    for r in rows:
        print(" | ".join(str(r[h]) for h in head))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
