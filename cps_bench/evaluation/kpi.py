"""Key performance indicators (KPIs) of the benchmark: pure numpy functions.

All per-step arrays have the time axis last: shape ``[N]`` for one episode or ``[E, N]`` for
``E`` episodes. Per-episode functions return a ``float`` for 1-D input and an array of shape
``[E]`` for 2-D input. The error is ``e = r - y`` with ``y`` the TRUE (not the attacked, measured)
plant output. ``episode_kpis`` averages the per-episode values over episodes.

Attack windows (in steps, ``N`` = episode length, ``Ts`` = sampling time), per episode:

* attack ``[k_a, k_b)``, the episode's own window (drawn per episode with
  ``attack.timing=random``; ``k_a = round(start * N)``, ``k_b = round(end * N)`` for fixed
  fractions, :func:`windows`);
* pre-attack ``[max(0, k_a - round(pre_window / Ts)), k_a)``;
* post-attack ``[k_b + round(post_delay / Ts), N)``;
* recovery ``[k_b, N)`` (where :func:`recovery` looks for the return into tolerance);
* from the attack on ``[k_a, N)`` (the window of :func:`rei`).

:func:`episode_kpis` takes either the fractions ``start, end`` (one window for every episode)
or the per-episode arrays ``k_a, k_b`` and computes every windowed KPI of an episode on that
episode's own windows. ``round`` is Python's built-in (round half to even).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cps_bench.config.base import attack_window

EPS = 1e-8
"""Guard against division by zero in ratio KPIs."""

KPI_KEYS: tuple[str, ...] = (
    "mse",
    "iae",
    "du",
    "adc",
    "adc_ratio",
    "mam",
    "mam_mean",
    "rei",
    "rei_rel",
    "t_rec_s",
    "recovered",
)

KPI_COLUMNS: tuple[str, ...] = (
    *KPI_KEYS,
    "step_time_max_ms",
    "step_time_mean_ms",
    "step_time_p99_ms",
    "train_time_s",
    "train_cpu_s",
    "cpu_pct",
    "mpc_fallbacks",
)
"""The KPI columns of ``eval/kpis.csv`` (after ``scenario``): the KPIs, then the cost columns."""
"""Keys returned by :func:`episode_kpis`, in this order."""

KPI_DIRECTION: dict[str, str] = {
    "mse": "min",
    "iae": "min",
    "du": "min",
    "train_time_s": "min",
    "cpu_pct": "min",
    "step_time_max_ms": "min",
    "step_time_mean_ms": "min",
    "step_time_p99_ms": "min",
    "train_cpu_s": "min",
    "adc": "max",
    "adc_ratio": "max",
    "mam": "max",
    "mam_mean": "max",
    "rei": "max",
    "rei_rel": "max",
    "recovered": "max",
    "t_rec_s": "min",
}
"""Whether smaller ("min") or larger ("max") values of a KPI are better."""

RADAR_KPIS: tuple[str, ...] = (
    "mse",
    "iae",
    "du",
    "train_time_s",
    "cpu_pct",
    "step_time_max_ms",
    "adc_ratio",
    "mam",
    "rei",
)
"""The nine KPIs drawn on the paper's radar charts."""


@dataclass(frozen=True)
class Windows:
    """Step-index windows of one episode layout (half-open intervals ``[lo, hi)``).

    Args:
        k_a: first attacked step.
        k_b: first step after the attack.
        pre: pre-attack window ``(lo, hi)``, ``hi == k_a``.
        post: post-attack window ``(lo, hi)``, ``hi == N`` (the episode length).
    """

    k_a: int
    k_b: int
    pre: tuple[int, int]
    post: tuple[int, int]

    @property
    def n_steps(self) -> int:
        """Episode length ``N`` the windows were built for."""
        return self.post[1]

    @property
    def attack(self) -> tuple[int, int]:
        """The attack window ``[k_a, k_b)``."""
        return self.k_a, self.k_b

    @property
    def recovery(self) -> tuple[int, int]:
        """The recovery window ``[k_b, N)``."""
        return self.k_b, self.n_steps


def windows(
    n_steps: int,
    Ts: float,
    start: float,
    end: float,
    pre_window: float = 5.0,
    post_delay: float = 3.0,
) -> Windows:
    """The windows of an attack given as fractions of the episode.

    Args:
        n_steps: episode length ``N`` in steps.
        Ts: sampling time in seconds.
        start: attack start as a fraction of the episode (``k_a = round(start * N)``).
        end: attack end as a fraction of the episode (``k_b = round(end * N)``).
        pre_window: length of the pre-attack window in seconds (clipped at step 0).
        post_delay: delay after the attack end before the post window starts, in seconds.

    Raises:
        ValueError: if a parameter is out of range or a window would be empty or inverted.
    """
    if not 0.0 <= start < end <= 1.0:
        raise ValueError(
            f"need 0 <= start < end <= 1 (fractions of the episode), got {start=}, {end=}"
        )
    if int(n_steps) != n_steps or n_steps <= 0:
        raise ValueError(f"n_steps must be a positive integer, got {n_steps!r}")
    n = int(n_steps)
    k_a, k_b = attack_window(start, end, n)
    if not k_a < k_b:
        raise ValueError(
            f"empty attack window [k_a={k_a}, k_b={k_b}) for N={n}, start={start}, end={end}"
        )
    return windows_at(n, Ts, k_a, k_b, pre_window=pre_window, post_delay=post_delay)


def windows_at(
    n_steps: int,
    Ts: float,
    k_a: int,
    k_b: int,
    pre_window: float = 5.0,
    post_delay: float = 3.0,
) -> Windows:
    """The windows of an attack given in steps ``[k_a, k_b)`` (one episode's own window).

    Args:
        n_steps: episode length ``N`` in steps.
        Ts: sampling time in seconds.
        k_a: first attacked step.
        k_b: first step after the attack.
        pre_window: length of the pre-attack window in seconds (clipped at step 0).
        post_delay: delay after the attack end before the post window starts, in seconds.

    Raises:
        ValueError: if a parameter is out of range or a window would be empty or inverted.
    """
    if int(n_steps) != n_steps or n_steps <= 0:
        raise ValueError(f"n_steps must be a positive integer, got {n_steps!r}")
    n = int(n_steps)
    if not Ts > 0:
        raise ValueError(f"Ts must be > 0, got {Ts!r}")
    if not pre_window > 0:
        raise ValueError(f"pre_window must be > 0 s, got {pre_window!r}")
    if not post_delay >= 0:
        raise ValueError(f"post_delay must be >= 0 s, got {post_delay!r}")
    if int(k_a) != k_a or int(k_b) != k_b or not 0 <= k_a < k_b <= n:
        raise ValueError(f"need integers 0 <= k_a < k_b <= N={n}, got k_a={k_a!r}, k_b={k_b!r}")
    k_a, k_b = int(k_a), int(k_b)
    pre_lo = max(0, k_a - round(pre_window / Ts))
    if not pre_lo < k_a:
        raise ValueError(
            f"empty pre-attack window [{pre_lo}, {k_a}): the attack starts at step {k_a} "
            f"(pre_window={pre_window} s, Ts={Ts} s); start the attack later"
        )
    post_lo = k_b + round(post_delay / Ts)
    if not post_lo < n:
        raise ValueError(
            f"empty post-attack window [{post_lo}, {n}): the attack ends at step {k_b} and "
            f"post_delay={post_delay} s = {round(post_delay / Ts)} steps (Ts={Ts} s); "
            "end the attack earlier or lengthen the episode"
        )
    return Windows(k_a=k_a, k_b=k_b, pre=(pre_lo, k_a), post=(post_lo, n))


# --------------------------------------------------------------------------- helpers


def _arr(x: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim not in (1, 2):
        raise ValueError(f"{name} must have shape [N] or [E, N], got {a.shape}")
    if a.shape[-1] == 0:
        raise ValueError(f"{name} has no steps (shape {a.shape})")
    return a


def _out(x: np.ndarray) -> float | np.ndarray:
    """0-d result -> float, else the per-episode array."""
    x = np.asarray(x, dtype=np.float64)
    return float(x) if x.ndim == 0 else x


def _check_len(a: np.ndarray, w: Windows, name: str) -> None:
    if a.shape[-1] != w.n_steps:
        raise ValueError(
            f"{name} has {a.shape[-1]} steps but the windows were built for N={w.n_steps}"
        )


def _mam_norm(y: np.ndarray, limits: tuple[float, float]) -> np.ndarray:
    p_min, p_max = float(limits[0]), float(limits[1])
    if not p_max > p_min:
        raise ValueError(f"mam limits need P_max > P_min, got {limits!r}")
    return np.clip((p_max - _arr(y, "y")) / (p_max - p_min), 0.0, 1.0)


# --------------------------------------------------------------------------- KPIs


def mse(e: np.ndarray) -> float | np.ndarray:
    """Mean squared tracking error ``1/N sum e_k^2``.

    Args:
        e: tracking error ``r - y``, shape ``[N]`` or ``[E, N]``.
    """
    e = _arr(e, "e")
    return _out(np.mean(e**2, axis=-1))


def iae(e: np.ndarray, Ts: float) -> float | np.ndarray:
    """Integral of absolute error ``sum |e_k| Ts``.

    Args:
        e: tracking error, shape ``[N]`` or ``[E, N]``.
        Ts: sampling time in seconds.
    """
    e = _arr(e, "e")
    return _out(np.sum(np.abs(e), axis=-1) * float(Ts))


def du(u: np.ndarray) -> float | np.ndarray:
    """Control effort smoothness ``1/(N-1) sum_{k>=1} (u_k - u_{k-1})^2``.

    Args:
        u: applied input, shape ``[N]`` or ``[E, N]`` with ``N >= 2``.
    """
    u = _arr(u, "u")
    if u.shape[-1] < 2:
        raise ValueError(f"du needs at least 2 steps, got shape {u.shape}")
    return _out(np.mean(np.diff(u, axis=-1) ** 2, axis=-1))


def _mse_pre_post(e: np.ndarray, w: Windows) -> tuple[np.ndarray, np.ndarray]:
    e = _arr(e, "e")
    _check_len(e, w, "e")
    pre = np.mean(e[..., w.pre[0] : w.pre[1]] ** 2, axis=-1)
    post = np.mean(e[..., w.post[0] : w.post[1]] ** 2, axis=-1)
    return pre, post


def adc(e: np.ndarray, w: Windows) -> float | np.ndarray:
    """Attack damage containment, the paper's literal formula.

    ``clip(1 - MSE_post / max(eps, MSE_pre), 0, 1)``.

    Args:
        e: tracking error, shape ``[N]`` or ``[E, N]``.
        w: episode windows (from :func:`windows`).
    """
    pre, post = _mse_pre_post(e, w)
    return _out(np.clip(1.0 - post / np.maximum(EPS, pre), 0.0, 1.0))


def adc_ratio(e: np.ndarray, w: Windows) -> float | np.ndarray:
    """Attack damage containment as a ratio ``clip(MSE_pre / max(eps, MSE_post), 0, 1)``.

    Args:
        e: tracking error, shape ``[N]`` or ``[E, N]``.
        w: episode windows (from :func:`windows`).
    """
    pre, post = _mse_pre_post(e, w)
    return _out(np.clip(pre / np.maximum(EPS, post), 0.0, 1.0))


def mam(y: np.ndarray, limits: tuple[float, float] = (0.0, 4.0)) -> float | np.ndarray:
    """Minimum admissibility margin: worst case over the episode of the normalised distance
    to the upper limit, ``min_k clip((P_max - y_k) / (P_max - P_min), 0, 1)``.

    Args:
        y: true plant output, shape ``[N]`` or ``[E, N]``.
        limits: ``(P_min, P_max)`` with ``P_max > P_min``.
    """
    return _out(np.min(_mam_norm(y, limits), axis=-1))


def mam_mean(y: np.ndarray, limits: tuple[float, float] = (0.0, 4.0)) -> float | np.ndarray:
    """Like :func:`mam` but averaged over the episode instead of the minimum.

    Args:
        y: true plant output, shape ``[N]`` or ``[E, N]``.
        limits: ``(P_min, P_max)`` with ``P_max > P_min``.
    """
    return _out(np.mean(_mam_norm(y, limits), axis=-1))


def _quality(e: np.ndarray, w: Windows, e_tol: float) -> np.ndarray:
    if not e_tol > 0:
        raise ValueError(f"e_tol must be > 0, got {e_tol!r}")
    e = _arr(e, "e")
    _check_len(e, w, "e")
    return np.exp(-np.abs(e) / float(e_tol))


def rei(e: np.ndarray, w: Windows, e_tol: float = 0.1) -> float | np.ndarray:
    """Resilience index (absolute): mean tracking quality from the attack start on.

    ``Q_k = exp(-|e_k| / e_tol)`` on the true error; ``rei = mean_{k in [k_a, N)} Q_k``: the
    area under the quality curve over the attack and the recovery, against the target
    quality 1 (the "resilience triangle" reading). A loop that tracks badly everywhere
    scores low, whatever it did before the attack.

    Args:
        e: tracking error, shape ``[N]`` or ``[E, N]``.
        w: episode windows (from :func:`windows` or :func:`windows_at`).
        e_tol: error tolerance scale (> 0).
    """
    q = _quality(e, w, e_tol)
    return _out(np.mean(q[..., w.k_a :], axis=-1))


def rei_rel(e: np.ndarray, w: Windows, e_tol: float = 0.1) -> float | np.ndarray:
    """Resilience index relative to the pre-attack quality (the former ``rei``).

    ``clip(mean_{k in [k_a, N)} Q_k / max(eps, mean_{k in pre} Q_k), 0, 1)``, ``Q_k`` as in
    :func:`rei`. A ratio to the controller's own quality before the attack, so a loop that
    tracks badly everywhere can score high.

    Args:
        e: tracking error, shape ``[N]`` or ``[E, N]``.
        w: episode windows (from :func:`windows` or :func:`windows_at`).
        e_tol: error tolerance scale (> 0).
    """
    q = _quality(e, w, e_tol)
    q_pre = np.mean(q[..., w.pre[0] : w.pre[1]], axis=-1)
    q_att = np.mean(q[..., w.k_a :], axis=-1)
    return _out(np.clip(q_att / np.maximum(EPS, q_pre), 0.0, 1.0))


def recovery(
    e: np.ndarray, w: Windows, Ts: float, e_tol: float = 0.1, hold: int = 10
) -> tuple[float | np.ndarray, float | np.ndarray]:
    """Recovery time after the attack end.

    ``k*`` is the first step ``>= k_b`` such that ``|e_j| <= e_tol`` for all ``j = k*..k*+hold-1``
    (all ``hold`` steps inside the episode). Then ``t_rec_s = (k* - k_b) Ts`` and
    ``recovered = 1``; without such a step ``t_rec_s = (N - k_b) Ts`` and ``recovered = 0``.

    Args:
        e: tracking error, shape ``[N]`` or ``[E, N]``.
        w: episode windows (from :func:`windows`).
        Ts: sampling time in seconds.
        e_tol: error tolerance.
        hold: number of consecutive in-tolerance steps required (>= 1).

    Returns:
        ``(t_rec_s, recovered)``: floats for 1-D input, arrays ``[E]`` for 2-D input;
        ``recovered`` is 1.0 or 0.0.
    """
    if int(hold) != hold or hold < 1:
        raise ValueError(f"hold must be a positive integer, got {hold!r}")
    hold = int(hold)
    e = _arr(e, "e")
    _check_len(e, w, "e")
    n = e.shape[-1]
    ok = np.abs(e[..., w.k_b :]) <= e_tol  # NaN -> False
    lead = e.shape[:-1]
    if ok.shape[-1] >= hold:
        full = np.lib.stride_tricks.sliding_window_view(ok, hold, axis=-1).all(axis=-1)
        found = full.any(axis=-1)
        first = np.argmax(full, axis=-1)
    else:
        found = np.zeros(lead, dtype=bool)
        first = np.zeros(lead, dtype=np.int64)
    t_rec = np.where(found, first, n - w.k_b) * float(Ts)
    return _out(t_rec), _out(found.astype(np.float64))


def episode_windows(
    n_steps: int,
    Ts: float,
    *,
    start: float | None = None,
    end: float | None = None,
    k_a: np.ndarray | int | None = None,
    k_b: np.ndarray | int | None = None,
    n_episodes: int = 1,
    pre_window: float = 5.0,
    post_delay: float = 3.0,
) -> list[Windows]:
    """One :class:`Windows` per episode, from fractions (the same for all) or per-episode steps.

    Give either ``start`` and ``end`` (fractions of the episode) or ``k_a`` and ``k_b``
    (integers or arrays of shape ``[E]``, one window per episode).
    """
    fractions = start is not None or end is not None
    steps = k_a is not None or k_b is not None
    given = (start, end) if fractions else (k_a, k_b)
    if fractions == steps or any(v is None for v in given):
        raise ValueError("give either start and end (fractions) or k_a and k_b (steps)")
    if fractions:
        w = windows(n_steps, Ts, start, end, pre_window=pre_window, post_delay=post_delay)
        return [w] * int(n_episodes)
    ka, kb = np.broadcast_arrays(np.atleast_1d(np.asarray(k_a)), np.atleast_1d(np.asarray(k_b)))
    if ka.ndim != 1 or (ka.size != n_episodes and ka.size != 1):
        raise ValueError(f"k_a, k_b need shape [{n_episodes}] (one per episode), got {ka.shape}")
    ka, kb = np.broadcast_to(ka, (n_episodes,)), np.broadcast_to(kb, (n_episodes,))
    return [
        windows_at(n_steps, Ts, int(a), int(b), pre_window=pre_window, post_delay=post_delay)
        for a, b in zip(ka, kb, strict=True)
    ]


def episode_kpis(
    r: np.ndarray,
    y: np.ndarray,
    u: np.ndarray,
    *,
    Ts: float,
    start: float | None = None,
    end: float | None = None,
    k_a: np.ndarray | int | None = None,
    k_b: np.ndarray | int | None = None,
    pre_window: float = 5.0,
    post_delay: float = 3.0,
    e_tol: float = 0.1,
    mam_limits: tuple[float, float] = (0.0, 4.0),
) -> dict[str, float]:
    """All KPIs of :data:`KPI_KEYS`, each averaged over episodes.

    Every windowed KPI of an episode is computed on that episode's own windows.

    Args:
        r: reference, shape ``[E, N]`` (or ``[N]`` for one episode; broadcast against ``y``).
        y: TRUE plant output, shape ``[E, N]`` or ``[N]``.
        u: applied input, shape ``[E, N]`` or ``[N]``.
        Ts: sampling time in seconds.
        start, end: attack window as fractions of the episode, the same for every episode.
        k_a, k_b: or the attack window in steps per episode (arrays ``[E]`` or integers).
        pre_window: pre-attack window length in seconds.
        post_delay: post-attack window delay in seconds.
        e_tol: error tolerance for ``rei``, ``rei_rel`` and recovery.
        mam_limits: ``(P_min, P_max)`` for ``mam`` / ``mam_mean``.

    Returns:
        ``{key: float}`` in :data:`KPI_KEYS` order; ``recovered`` is the recovered fraction.
    """
    r2 = np.atleast_2d(_arr(r, "r"))
    y2 = np.atleast_2d(_arr(y, "y"))
    u2 = np.atleast_2d(_arr(u, "u"))
    try:
        r2, y2 = np.broadcast_arrays(r2, y2)
    except ValueError as exc:
        raise ValueError(f"r {r2.shape} and y {y2.shape} do not broadcast") from exc
    if u2.shape != y2.shape:
        raise ValueError(f"u has shape {u2.shape}, expected {y2.shape} like y")
    E, N = y2.shape
    ws = episode_windows(
        N, Ts, start=start, end=end, k_a=k_a, k_b=k_b, n_episodes=E,
        pre_window=pre_window, post_delay=post_delay,
    )  # fmt: skip
    e = r2 - y2
    per_episode = {k: np.empty(E) for k in KPI_KEYS}
    for i, w in enumerate(ws):
        t_rec, rec = recovery(e[i], w, Ts, e_tol)
        values = {
            "adc": adc(e[i], w),
            "adc_ratio": adc_ratio(e[i], w),
            "rei": rei(e[i], w, e_tol),
            "rei_rel": rei_rel(e[i], w, e_tol),
            "t_rec_s": t_rec,
            "recovered": rec,
        }
        for k, v in values.items():
            per_episode[k][i] = v
    per_episode.update(
        mse=mse(e),
        iae=iae(e, Ts),
        du=du(u2),
        mam=mam(y2, mam_limits),
        mam_mean=mam_mean(y2, mam_limits),
    )
    return {k: float(np.mean(per_episode[k])) for k in KPI_KEYS}
