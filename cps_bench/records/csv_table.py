"""One way to write a table of dict rows as CSV: full float precision, ``nan`` when not finite."""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

from cps_bench.records import atomic


def cell(v: object) -> str:
    """A CSV cell: floats round-trip exactly (``repr``), non-finite ones are ``nan``."""
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else "nan"
    return str(v)


def write_rows(path: Path, columns: Sequence[str], rows: Iterable[Mapping]) -> Path:
    """``columns`` as the header, then one line per row (its values in that order); atomic."""
    with atomic.open_atomic(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(columns)
        for row in rows:
            w.writerow([cell(row[c]) for c in columns])
    return Path(path)
