"""The report's gap to the oracle: paired per seed, per scenario (cps_bench/report/oracle.py)."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from cps_bench.report import build as report
from cps_bench.report import oracle as report_oracle

SCEN = ("none", "fdi", "all")
SEEDS = (0, 1, 2)
# MSE of (configuration, scenario) = base + 0.001 * seed (the seed effect is shared: paired)
BASE = {
    ("mpc_oracle", "none"): 0.010,
    ("mpc_oracle", "fdi"): 0.010,
    ("mpc", "none"): 0.015,
    ("mpc", "fdi"): 0.050,
    ("pid", "none"): 0.040,
    ("pid", "fdi"): 0.080,
}


def _write(d: Path, controller: str, algo: str, seed: int) -> None:
    name = "mpc" if controller == "mpc_oracle" else controller
    oracle = "true" if controller == "mpc_oracle" else "false"
    (d / ".hydra").mkdir(parents=True)
    (d / ".hydra" / "config.yaml").write_text(
        f"seed: {seed}\ncontroller:\n  name: {name}\n  oracle: {oracle}\n"
        f"algo:\n  name: {algo}\nreward:\n  name: lya\n"
    )
    (d / "eval").mkdir()
    with (d / "eval" / "kpis.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scenario", *report.KPI_COLUMNS])
        for sc in SCEN:
            if sc == "all":
                mse = (BASE[(controller, "none")] + BASE[(controller, "fdi")]) / 2
            else:
                mse = BASE[(controller, sc)]
            row = {k: 0.5 for k in report.KPI_COLUMNS} | {"mse": mse + 0.001 * seed}
            w.writerow([sc, *(repr(row[k]) for k in report.KPI_COLUMNS)])


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep")
    for controller, algo in (("mpc_oracle", "none"), ("mpc", "none"), ("pid", "ppo")):
        for s in SEEDS:
            _write(root / f"{controller}_{algo}_s{s}", controller, algo, s)
    return root, report.build_report(root, n_boot=200)


def _rows(path: Path) -> dict[tuple[str, str], dict]:
    with path.open() as f:
        return {(r["config"], r["scenario"]): r for r in csv.DictReader(f)}


def test_the_oracle_is_a_configuration_of_its_own(built):
    _, res = built
    assert "mpc_oracle/none" in res.configurations and "mpc/none" in res.configurations


def test_gap_per_scenario_is_the_paired_difference(built):
    root, res = built
    path = root / "report" / "oracle_gap.csv"
    assert path in res.files
    rows = _rows(path)
    assert {c for c, _ in rows} == {"mpc/none", "pid/ppo/lya"}  # not the oracle itself
    r = rows[("mpc/none", "fdi")]
    assert float(r["gap_mean"]) == pytest.approx(0.040)
    # the seed effect is common to both: every paired difference is 0.040, so is the CI
    assert float(r["gap_lo"]) == pytest.approx(0.040) and float(r["gap_hi"]) == pytest.approx(0.040)
    assert float(r["ratio"]) == pytest.approx(0.051 / 0.011)
    assert r["seeds"] == "0;1;2"
    assert float(rows[("pid/ppo/lya", "none")]["gap_mean"]) == pytest.approx(0.030)
    assert float(rows[("pid/ppo/lya", "all")]["gap_mean"]) == pytest.approx(0.050)


def test_kpis_md_has_the_gap_section(built):
    root, _ = built
    md = (root / "report" / "kpis.md").read_text()
    section = md.split("## Gap to the oracle (MSE, paired over seeds)")[1].split("\n## ")[0]
    line = next(ln for ln in section.splitlines() if ln.startswith("| `mpc/none`"))
    cells = [c.strip() for c in line.strip("|").split("|")]
    header = next(ln for ln in section.splitlines() if ln.startswith("| configuration"))
    cols = [c.strip() for c in header.strip("|").split("|")]
    assert cols[:2] == ["configuration", "seeds"] and "fdi" in cols
    assert cells[cols.index("fdi")].startswith("+0.04 [+0.04, +0.04] (×4.64)")


def test_no_oracle_no_file(tmp_path):
    for s in SEEDS:
        _write(tmp_path / f"mpc_s{s}", "mpc", "none", s)
    res = report.build_report(tmp_path, n_boot=50)
    assert not (tmp_path / "report" / "oracle_gap.csv").exists()
    assert (
        "No oracle (`mpc_oracle/none`) in the sweep."
        in (tmp_path / "report" / "kpis.md").read_text()
    )
    assert report_oracle.gap_rows([], ["all"]) == []
    assert res.n_jobs == 3
