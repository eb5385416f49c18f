"""Detector calibration and threshold sweeps (what ``detector.far`` turns into).

:func:`calibrate` runs ``detector.calib_episodes`` attack-free episodes with the
*training* seed (``cfg.seed``; the evaluation uses ``cfg.seed + eval.seed_offset``) and
the configured controller at its fixed parameters, with the detector monitoring only
(no threshold, so no alarm and no response):

1. ``σ`` (unless ``detector.sigma > 0``): the robust scale ``1.4826 · median |ρ|`` of
   the non-zero residuals;
2. ``h`` (unless ``detector.threshold > 0``): the smallest threshold whose alarm-onset
   rate, replayed offline on the recorded ``z`` with the detector's own statistic
   (:func:`offline_alarms`), is at most ``detector.far`` per step.

The offline replay is exact up to each episode's first alarm (until then the residuals
do not depend on the threshold); after an alarm the real detector's estimate runs open
loop, so the rate measured in closed loop (:func:`measured_far`, a test) is the check.
:func:`threshold_sweep` applies the same replay to recorded evaluation episodes for the
ROC-style curves (detection rate against false alarms per minute).
"""

from __future__ import annotations

import copy
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from cps_bench.config.schema import Config
from cps_bench.controllers.assembly import make_env
from cps_bench.envs.detector import alarm_step, stat_state
from cps_bench.evaluation import kpi_detection
from cps_bench.records import atomic

CALIBRATION_FILE = "detector_calibration.json"


@dataclass
class Calibration:
    """A detector's calibration, stored with the run (``detector_calibration.json``)."""

    detector: str
    far_target: float  # alarm onsets per step
    threshold: float
    sigma: float
    far_calib: float  # onset rate of the offline replay on the calibration episodes
    episodes: int
    steps: int
    seed: int
    threshold_given: bool
    sigma_given: bool

    def save(self, path: Path) -> Path:
        return atomic.write_text(path, json.dumps(asdict(self), indent=2) + "\n")

    def apply(self, cfg: Config) -> Config:
        """A copy of ``cfg`` with the calibrated threshold and σ."""
        out = copy.deepcopy(cfg)
        out.detector.threshold, out.detector.sigma = self.threshold, self.sigma
        return out


@torch.no_grad()
def record(
    cfg: Config,
    episodes: int,
    *,
    seed: int,
    attack: str = "none",
    threshold: float | None = None,
    sigma: float | None = None,
) -> dict[str, np.ndarray]:
    """Roll out ``episodes`` episodes of ``attack`` (fixed controller, zero action).

    Returns ``[E, N]`` arrays of the detector's keys (``residual, z, stat, alarm``) and
    the ground truth ``attack``.
    """
    env = make_env(
        cfg,
        episodes,
        attacks=[attack],
        seed=seed,
        detector={"threshold": threshold, "sigma": sigma},
    )
    zeros = torch.zeros(env.action_spec.shape, dtype=env.action_spec.dtype)

    def policy(td):
        return td.set("action", zeros)

    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(cfg.episode.steps, policy, break_when_any_done=False)
    nxt = td.get("next")
    out = {k: nxt.get(("detector", k)).double().numpy() for k in ("residual", "z", "stat")}
    out["alarm"] = nxt.get(("detector", "alarm")).numpy()
    out["attack"] = nxt.get(("attack", "active")).numpy()
    return out


def offline_alarms(
    kind: str,
    z: np.ndarray,
    thresholds: np.ndarray,
    *,
    drift: float,
    window: int,
    hold: int,
    clear: float,
) -> np.ndarray:
    """The alarm level ``[H, E, N]`` of the detector replayed on ``z`` ``[E, N]``, per threshold."""
    H = len(thresholds)
    E, N = z.shape
    zt = torch.from_numpy(np.ascontiguousarray(z, dtype=np.float64))
    h = torch.as_tensor(np.asarray(thresholds, dtype=np.float64)).reshape(H, 1)
    st = stat_state(kind, (H, E), window)
    alarm = torch.zeros(H, E, N, dtype=torch.bool)
    for k in range(N):
        alarm_step(
            kind, zt[:, k].expand(H, E), st, drift=drift, threshold=h, hold=hold, clear=clear
        )
        alarm[:, :, k] = st["alarm"]
    return alarm.numpy()


def onset_rate(alarm: np.ndarray) -> np.ndarray:
    """Alarm onsets per step, per threshold (``alarm`` ``[H, E, N]``)."""
    return kpi_detection.onsets(alarm).mean(axis=(-2, -1))


def candidate_thresholds(stat: np.ndarray, n: int = 160) -> np.ndarray:
    """Geometric grid from the median of the recorded statistic to 1.5 × its maximum."""
    s = stat[np.isfinite(stat) & (stat > 0)]
    lo = float(np.quantile(s, 0.5)) if s.size else 1e-3
    hi = max(1.5 * float(s.max()) if s.size else 1.0, lo * 1.01)
    return np.geomspace(max(lo, 1e-6), hi, n)


def _pick_threshold(cfg: Config, z: np.ndarray, stat: np.ndarray) -> tuple[float, float]:
    d = cfg.detector
    grid = candidate_thresholds(stat)
    alarms = offline_alarms(d.name, z, grid, **_params(d))
    rate = onset_rate(alarms)
    ok = np.flatnonzero(rate <= d.far)
    i = int(ok[0]) if ok.size else len(grid) - 1
    return float(grid[i]), float(rate[i])


def calibrate(cfg: Config) -> Calibration:
    """Threshold and σ of ``cfg.detector`` for its target false-alarm rate (module docstring)."""
    d = cfg.detector
    if d.name == "none":
        raise ValueError("detector=none has nothing to calibrate")
    E, seed = d.calib_episodes, cfg.seed
    sigma = d.sigma
    if sigma <= 0:
        rec = record(cfg, E, seed=seed, threshold=math.inf, sigma=1.0)
        res = np.abs(rec["residual"])
        res = res[res > 0]
        sigma = float(1.4826 * np.median(res)) if res.size else 1e-6
        sigma = max(sigma, 1e-9)
    rec = record(cfg, E, seed=seed, threshold=math.inf, sigma=sigma)
    if d.threshold > 0:
        h = d.threshold
        far = float(onset_rate(offline_alarms(d.name, rec["z"], np.array([h]), **_params(d)))[0])
    else:
        h, far = _pick_threshold(cfg, rec["z"], rec["stat"])
    return Calibration(
        detector=d.name,
        far_target=d.far,
        threshold=h,
        sigma=sigma,
        far_calib=far,
        episodes=E,
        steps=cfg.episode.steps,
        seed=seed,
        threshold_given=d.threshold > 0,
        sigma_given=d.sigma > 0,
    )


def _params(d) -> dict:
    return {"drift": d.drift, "window": d.window, "hold": d.hold, "clear": d.clear}


def measured_far(cfg: Config, episodes: int, *, seed: int) -> float:
    """Alarm onsets per step of the calibrated detector in closed loop, attack-free."""
    rec = record(cfg, episodes, seed=seed)
    return float(kpi_detection.onsets(rec["alarm"]).mean())


ROC_FACTORS = (0.25, 0.35, 0.5, 0.7, 1.0, 1.4, 2.0, 2.8, 4.0, 5.6, 8.0)
"""Thresholds of the ROC-style sweeps, as multiples of the calibrated one."""


def threshold_sweep(
    kind: str,
    z: np.ndarray,
    attack: np.ndarray,
    thresholds: np.ndarray,
    *,
    Ts: float,
    drift: float,
    window: int,
    hold: int,
    clear: float,
) -> list[dict[str, float]]:
    """Detection KPIs of the detector replayed on recorded ``z`` for each threshold."""
    alarms = offline_alarms(kind, z, thresholds, drift=drift, window=window, hold=hold, clear=clear)
    return [
        {"threshold": float(h), **kpi_detection.detection_kpis(a, attack, Ts)}
        for h, a in zip(thresholds, alarms)
    ]


def roc_rows(cfg: Config, scenario: str, z: np.ndarray, attack: np.ndarray) -> list[dict]:
    """:func:`threshold_sweep` over :data:`ROC_FACTORS` × the run's threshold, for ``roc.csv``."""
    d = cfg.detector
    grid = np.asarray(ROC_FACTORS) * d.threshold
    rows = threshold_sweep(d.name, z, attack, grid, Ts=cfg.plant.Ts, **_params(d))
    return [
        {"scenario": scenario, "factor": f, **row} for f, row in zip(ROC_FACTORS, rows, strict=True)
    ]


def calibrate_run(cfg: Config, job_dir: Path, tracker=None, say=print) -> Config:
    """Calibrate the run's detector, store it in ``job_dir`` and the tracker; the new config.

    A run without a detector is returned unchanged.
    """
    if cfg.detector.name == "none":
        return cfg
    d = cfg.detector
    say(
        f"[cps_bench] calibrating detector={d.name} for far={d.far:g}/step on "
        f"{d.calib_episodes} attack-free episodes (seed {cfg.seed})"
    )
    cal = calibrate(cfg)
    path = cal.save(job_dir / CALIBRATION_FILE)
    say(
        f"[cps_bench]   threshold={cal.threshold:.4g} sigma={cal.sigma:.4g} "
        f"(calibration far={cal.far_calib:.2e}/step) -> {path.name}"
    )
    if tracker is not None:
        tracker.log_metrics(
            {
                "detector/threshold": cal.threshold,
                "detector/sigma": cal.sigma,
                "detector/far_calib": cal.far_calib,
            }
        )
        tracker.log_artifact(path)
    return cal.apply(cfg)


ROC_COLUMNS = ("scenario", "factor", "threshold", *kpi_detection.DETECTION_KEYS)
"""Columns of ``eval/roc.csv``."""
