"""Calibration for a target false-alarm rate, and the detector's bad input."""

from __future__ import annotations

import json

import pytest

from cps_bench.config.schema import load
from cps_bench.evaluation.detection import CALIBRATION_FILE, calibrate, calibrate_run, measured_far
from cps_bench.runner.cli import precheck


@pytest.mark.parametrize("kind", [pytest.param("chi2", marks=pytest.mark.slow), "cusum"])
def test_calibrated_far_holds_on_fresh_attack_free_episodes(kind):
    far = 0.005
    cfg = load([f"detector={kind}", f"detector.far={far}", "controller=pid"])
    cal = calibrate(cfg)
    assert cal.seed == cfg.seed and cal.episodes == cfg.detector.calib_episodes
    assert cal.threshold > 0 and 0.001 < cal.sigma < 0.05
    assert cal.far_calib <= far
    # fresh episodes (other seed), closed loop, the detector in force: about 96 onsets expected
    got = measured_far(cal.apply(cfg), 64, seed=cfg.seed + 424242)
    assert 0.5 * far <= got <= 1.5 * far, got


def test_given_threshold_and_sigma_are_kept_and_calibration_is_stored(tmp_path):
    cfg = load(
        ["detector=cusum", "detector.threshold=7.5", "detector.sigma=0.02", "controller=pid"]
    )
    cfg.detector.calib_episodes = 4
    out = calibrate_run(cfg, tmp_path, tracker=None, say=lambda m: None)
    stored = json.loads((tmp_path / CALIBRATION_FILE).read_text())
    assert stored["threshold"] == 7.5 and stored["sigma"] == 0.02
    assert stored["threshold_given"] and stored["sigma_given"] and stored["detector"] == "cusum"
    assert out.detector.threshold == 7.5 and cfg.detector.threshold == 7.5  # the copy, same values
    plain = load(["controller=pid"])
    assert calibrate_run(plain, tmp_path / "none") is plain


@pytest.mark.parametrize(
    "args, message",
    [
        (["detector=cusum", "detector.far=0"], "error"),
        (["detector=cusum", "detector.far=1.5"], "error"),
        (["detector=foo"], "detector=foo is not an option: one of chi2, cusum, none"),
        (["detector=cusum", "detector.response=kalman"], "error"),
        (["detector.response=model"], "error"),
        (["detector=chi2", "detector.window=0"], "error"),
    ],
)
def test_bad_input_is_one_line_naming_the_key(args, message):
    err = precheck(args)
    assert err is not None and "\n" not in err
    key = args[-1].split("=")[0]
    assert err.startswith(f"{key}=")
    if message != "error":
        assert err == message
    expected = {
        "detector.far": "must be in (0, 1)",
        "detector.response": "one of none, model" if "kalman" in args[-1] else "needs a detector",
        "detector.window": "must be >= 1",
    }
    if key in expected:
        assert expected[key] in err
