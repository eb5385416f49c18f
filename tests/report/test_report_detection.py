"""The report's detection section on a synthetic sweep whose answer is known."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import pytest

from cps_bench.evaluation.detection import ROC_COLUMNS, ROC_FACTORS
from cps_bench.report import build as report
from cps_bench.report import detection as report_detection

SCEN = ("none", "drift", "fdi")
# MSE per (controller, detector) and seed; the detector run is paired with its twin
MSE = {
    ("mpc", None): {"none": [1.0, 1.1, 0.9], "drift": [2.0, 2.2, 1.8], "fdi": [3.0, 3.3, 2.7]},
    ("mpc", "cusum"): {"none": [1.0, 1.1, 0.9], "drift": [1.0, 1.1, 0.9], "fdi": [1.2, 1.3, 1.1]},
    ("pid", None): {"none": [1.0, 1.0, 1.0], "drift": [2.0, 2.0, 2.0], "fdi": [2.0, 2.0, 2.0]},
    ("pid", "cusum"): {"none": [1.0, 1.0, 1.0], "drift": [1.5, 1.4, 1.6], "fdi": [0.5, 0.6, 0.4]},
}
FA_NONE = {"mpc": 0.5, "pid": 2.0}  # false alarms per minute in `none`: pid misses the target


def _write_job(d: Path, controller: str, detector: str | None, seed: int) -> None:
    (d / ".hydra").mkdir(parents=True)
    det = f"detector:\n  name: {detector}\n  response: model\n" if detector else ""
    (d / ".hydra" / "config.yaml").write_text(
        f"seed: {seed}\ncontroller:\n  name: {controller}\nalgo:\n  name: none\n{det}"
    )
    (d / "eval").mkdir()
    cols = ["scenario", "mse", "det_rate", "false_alarms_per_min", "det_delay_s"]
    with (d / "eval" / "kpis.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for sc in SCEN:
            mse = MSE[(controller, detector)][sc][seed]
            det = ["nan"] * 3
            if detector:
                fa = FA_NONE[controller] if sc == "none" else 0.1
                det = ["nan" if sc == "none" else "1.0", repr(fa), "nan" if sc == "none" else "0.5"]
            w.writerow([sc, repr(mse), *det])
    if detector:
        with (d / "eval" / "roc.csv").open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(ROC_COLUMNS)
            for sc in SCEN:
                for fac in ROC_FACTORS:
                    rate = "nan" if sc == "none" else repr(min(1.0, fac))
                    w.writerow([sc, fac, 5.0 * fac, rate, repr(3.0 / fac), "0.1"])


@pytest.fixture
def sweep(tmp_path: Path) -> Path:
    n = 0
    for (controller, detector), _ in MSE.items():
        for seed in range(3):
            _write_job(
                tmp_path / f"{n}_{controller}_{detector}_s{seed}", controller, detector, seed
            )
            n += 1
    return tmp_path


def test_labels_split_into_twin_and_variant():
    assert report_detection.split("mpc+cusum-model/none") == ("mpc/none", "cusum-model")
    assert report_detection.split("pid/ppo/lya") == ("pid/ppo/lya", None)
    assert report_detection.split("pid+chi2-none/ppo/lya") == ("pid/ppo/lya", "chi2-none")


def test_paired_rows_target_and_files(sweep: Path):
    res = report.build_report(sweep, n_boot=500)
    assert "mpc+cusum-model/none" in res.configurations and "mpc/none" in res.configurations
    rows = {(r["config"], r["scenario"]): r for r in report_detection.pair_rows(
        report.group_jobs(report.load_job(d) for d in report.find_job_dirs(sweep, sweep / "report")),
        n_boot=500,
    )}  # fmt: skip
    mpc_fdi = rows[("mpc+cusum-model/none", "fdi")]
    assert mpc_fdi["twin"] == "mpc/none" and mpc_fdi["n_seeds"] == 3
    assert mpc_fdi["diff_mean"] == pytest.approx((1.2 - 3.0 + 1.3 - 3.3 + 1.1 - 2.7) / 3)
    assert mpc_fdi["rel_diff_pct"] == pytest.approx(-60.0)
    assert mpc_fdi["verdict"] == "better"
    assert rows[("mpc+cusum-model/none", "none")]["verdict"] == "undecided"  # identical MSE
    assert rows[("pid+cusum-model/none", "drift")]["rel_diff_pct"] == pytest.approx(-25.0)
    assert rows[("pid+cusum-model/none", "none")]["false_alarms_per_min"] == pytest.approx(2.0)
    checks = {c["config"]: c for c in report_detection.target_checks(list(rows.values()))}
    assert checks["mpc+cusum-model/none"]["met"]  # -50 % and -60 %, 0.5 false alarms/min
    assert not checks["pid+cusum-model/none"]["met"]  # drift only -25 %, 2 false alarms/min
    out = sweep / "report"
    assert (out / "roc_cusum.png").stat().st_size > 5000
    with (out / "detection.csv").open() as f:
        got = list(csv.DictReader(f))
    assert len(got) == 2 * (len(SCEN) + 1)  # "all" is computed by the report
    assert all(math.isfinite(float(r["mse"])) for r in got)
    md = (out / "kpis.md").read_text()
    assert "## Detection" in md and "| mpc+cusum-model/none | not met" not in md
    assert "| mpc+cusum-model/none | -50.0 | -60.0 | 0.50 | met |" in md
    assert "| pid+cusum-model/none | -25.0 | +0.0" not in md


def test_roc_curves_average_seeds_against_false_alarms_in_none(sweep: Path):
    jobs = [report.load_job(d) for d in report.find_job_dirs(sweep)]
    curves = report_detection.roc_curves(report.group_jobs(jobs))
    c = curves["mpc+cusum-model/none"]["fdi"]
    i = list(c["factor"]).index(0.5)
    assert c["det_rate"][i] == pytest.approx(0.5) and c["fa"][i] == pytest.approx(6.0)
    assert "none" not in curves["mpc+cusum-model/none"]
