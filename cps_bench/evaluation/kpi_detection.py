"""Detection KPIs against the ground-truth attack flag: pure numpy functions.

Inputs are ``[E, N]`` boolean arrays (episodes × steps): ``alarm`` (the detector's alarm
level) and ``attack`` (the environment's ground truth ``("attack", "active")``). An
*alarm onset* is a step where the alarm turns on (``alarm_k`` and not ``alarm_{k-1}``;
an alarm on at step 0 counts as an onset). An episode's attack window is the span of
its flagged steps ``[k_a, k_b)`` (first flagged step, last + 1), so windows drawn per
episode are handled. Per scenario:

* ``det_rate``: fraction of attacked episodes with an alarm onset inside their window
  (NaN when no episode is attacked);
* ``false_alarms_per_min``: alarm onsets at unflagged steps per minute of unflagged time;
* ``det_delay_s``: mean over detected episodes of ``(first onset in the window - k_a) Ts``
  (NaN when none is detected).
"""

from __future__ import annotations

import numpy as np

DETECTION_KEYS: tuple[str, ...] = ("det_rate", "false_alarms_per_min", "det_delay_s")
"""Keys returned by :func:`detection_kpis`, in this order (columns of ``kpis.csv``)."""

ISOLATION_KEYS: tuple[str, ...] = ("iso_decided", "iso_acc")
"""Keys returned by :func:`isolation_kpis` (``kpis.csv`` columns after the detection KPIs;
NaN unless ``detector.response=isolate`` and the scenario is attacked)."""


def onsets(alarm: np.ndarray) -> np.ndarray:
    """Rising edges of ``alarm`` along the last axis (same shape, bool).

    Examples:
        >>> onsets(np.array([0, 1, 1, 0, 1], bool)).astype(int).tolist()
        [0, 1, 0, 0, 1]
    """
    a = np.asarray(alarm, dtype=bool)
    prev = np.concatenate([np.zeros_like(a[..., :1]), a[..., :-1]], axis=-1)
    return a & ~prev


def _windows(attack: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(attacked [E], k_a [E], k_b [E])`` from the flag (k_a = k_b = 0 if not attacked)."""
    f = np.asarray(attack, dtype=bool)
    attacked = f.any(-1)
    N = f.shape[-1]
    k_a = np.where(attacked, f.argmax(-1), 0)
    k_b = np.where(attacked, N - f[..., ::-1].argmax(-1), 0)
    return attacked, k_a, k_b


def detection_kpis(alarm: np.ndarray, attack: np.ndarray, Ts: float) -> dict[str, float]:
    """``det_rate``, ``false_alarms_per_min`` and ``det_delay_s`` of ``E`` episodes.

    Examples:
        >>> alarm = np.array([[0, 0, 0, 1, 1, 0], [1, 0, 0, 0, 0, 0]], bool)
        >>> attack = np.array([[0, 0, 1, 1, 1, 0], [0, 0, 1, 1, 0, 0]], bool)
        >>> k = detection_kpis(alarm, attack, Ts=10.0)
        >>> k["det_rate"], k["det_delay_s"], round(k["false_alarms_per_min"], 3)
        (0.5, 10.0, 0.857)
    """
    alarm = np.atleast_2d(np.asarray(alarm, dtype=bool))
    attack = np.atleast_2d(np.asarray(attack, dtype=bool))
    if alarm.shape != attack.shape:
        raise ValueError(f"alarm {alarm.shape} and attack {attack.shape} must have one shape")
    on = onsets(alarm)
    attacked, k_a, _ = _windows(attack)
    hit = (on & attack).any(-1) & attacked
    first = np.where(on & attack, np.arange(alarm.shape[-1]), alarm.shape[-1]).min(-1)
    delays = (first - k_a)[hit] * Ts
    minutes = (~attack).sum() * Ts / 60.0
    false = (on & ~attack).sum()
    return {
        "det_rate": float(hit[attacked].mean()) if attacked.any() else float("nan"),
        "false_alarms_per_min": float(false / minutes) if minutes > 0 else float("nan"),
        "det_delay_s": float(delays.mean()) if hit.any() else float("nan"),
    }


def no_detector() -> dict[str, float]:
    """The detection and isolation KPIs of a run without a detector (all NaN)."""
    return dict.fromkeys((*DETECTION_KEYS, *ISOLATION_KEYS), float("nan"))


def mean_rows(rows: list[dict[str, float]]) -> dict[str, float]:
    """The ``all`` row: the NaN-ignoring mean of each key over scenarios."""
    out = {}
    for k in (*DETECTION_KEYS, *ISOLATION_KEYS):
        v = np.array([r.get(k, np.nan) for r in rows], dtype=float)
        out[k] = float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
    return out


def isolation_kpis(hypothesis: np.ndarray, attack: np.ndarray, truth: int) -> dict[str, float]:
    """``iso_decided`` and ``iso_acc`` of ``E`` episodes (``detector.response=isolate``).

    ``hypothesis`` ``[E, N]`` is the detector's decision per step (0 undecided, 1 sensor,
    2 actuator), ``truth`` the attacked channel (1 sensor, 2 actuator). ``iso_decided``: the
    fraction of attacked episodes with a decision inside their window; ``iso_acc``: the
    fraction of those whose first decision there is ``truth`` (NaN when none decided).

    Examples:
        >>> hyp = np.array([[0, 0, 1, 1, 0], [0, 2, 2, 0, 0], [0, 0, 0, 0, 0]])
        >>> attack = np.array([[0, 1, 1, 1, 0], [0, 1, 1, 0, 0], [0, 1, 1, 0, 0]], bool)
        >>> k = isolation_kpis(hyp, attack, truth=1)
        >>> round(k["iso_decided"], 3), k["iso_acc"]
        (0.667, 0.5)
    """
    hyp = np.atleast_2d(np.asarray(hypothesis)).astype(np.int64)
    attack = np.atleast_2d(np.asarray(attack, dtype=bool))
    if hyp.shape != attack.shape:
        raise ValueError(f"hypothesis {hyp.shape} and attack {attack.shape} must have one shape")
    attacked = attack.any(-1)
    inside = np.where(attack, hyp, 0)
    decided = (inside > 0).any(-1) & attacked
    first = inside[np.arange(len(hyp)), (inside > 0).argmax(-1)]
    n = int(attacked.sum())
    return {
        "iso_decided": float(decided.sum() / n) if n else float("nan"),
        "iso_acc": float((first[decided] == truth).mean()) if decided.any() else float("nan"),
    }
