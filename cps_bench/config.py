"""Typed configuration schemas (SPEC §11), registered in Hydra's ConfigStore.

Every option file under ``conf/<group>/`` starts with ``defaults: [<schema>, _self_]``
so a typo in a key or a wrong type fails when the config is composed, and the
range checks in ``__post_init__`` run when the config is turned into objects with
:func:`to_object`. A violation raises :class:`ConfigError`, whose message is one
line naming the key and what is allowed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

from cps_bench.scenarios import HELDOUT

ATTACKS = ("none", "drift", "noise", "dos", "fdi", "replay")
TRAINED_ATTACKS = ("none", "drift", "noise", "dos", "fdi")
"""The default training mix and in-distribution suite (``replay`` is held out)."""
TIMINGS = ("random", "fixed")
MAGNITUDES = ("nominal", "random")
CONTROLLERS = ("pid", "mpc", "adaptive", "koopman")
ALGOS = ("none", "ppo", "ddpg")
REWARDS = ("exp", "pro", "lya", "lin")
DETECTORS = ("none", "chi2", "cusum")
RESPONSES = ("none", "model")
CRITICS = ("actor_obs", "privileged")
ACTION_MODES = ("increment", "residual", "log_increment")
OBS_MODES = ("paper", "extended")


class ConfigError(ValueError):
    """A configuration value is out of range or inconsistent; the message names the key."""

    def __init__(self, key: str, value: Any, allowed: str):
        self.key = key
        super().__init__(f"{key}={value!r} is not allowed: {allowed}")


def _check(ok: bool, key: str, value: Any, allowed: str) -> None:
    if not ok:
        raise ConfigError(key, value, allowed)


def _finite(key: str, value: float) -> None:
    _check(math.isfinite(value), key, value, "must be a finite number")


def _one_of(key: str, value: str, options: tuple[str, ...]) -> None:
    _check(value in options, key, value, "one of " + ", ".join(options))


@dataclass
class PlantConfig:
    """First-order LPV plant, SPEC §1."""

    name: str = "lpv"
    Ts: float = 0.1
    K: float = 1.5
    tau_mean: float = 2.0
    tau_std: float = 0.5
    tau_schedule: str = "episode"  # episode | sinusoid
    tau_period: float = 10.0  # T_tau in seconds, for tau_schedule=sinusoid
    u_min: float = 0.0
    u_max: float = 10.0
    x0: float = 0.0

    def __post_init__(self) -> None:
        for k in ("Ts", "K", "tau_mean", "tau_std", "tau_period", "u_min", "u_max", "x0"):
            _finite(f"plant.{k}", getattr(self, k))
        _check(self.Ts > 0, "plant.Ts", self.Ts, "must be > 0")
        _check(self.tau_std >= 0, "plant.tau_std", self.tau_std, "must be >= 0")
        _check(
            self.tau_mean - self.tau_std > self.Ts,
            "plant.tau_mean",
            self.tau_mean,
            f"plant.tau_mean - plant.tau_std must be > plant.Ts={self.Ts} "
            f"(got tau_std={self.tau_std}); else the discretisation is unstable",
        )
        _check(self.tau_period > 0, "plant.tau_period", self.tau_period, "must be > 0")
        _one_of("plant.tau_schedule", self.tau_schedule, ("episode", "sinusoid"))
        _check(
            self.u_min < self.u_max,
            "plant.u_min",
            self.u_min,
            f"must be < plant.u_max={self.u_max}",
        )


@dataclass
class ChannelConfig:
    """Lossy network channel on the measurement path, SPEC §2."""

    name: str = "lossy"
    enabled: bool = True  # channel=ideal sets this to false: y_meas = y
    noise_std: float = 0.01
    p_drop: float = 0.05
    max_delay: int = 2
    drift_start: float = 0.3
    drift_rate: float = 2e-4

    def __post_init__(self) -> None:
        for k in ("noise_std", "p_drop", "drift_start", "drift_rate"):
            _finite(f"channel.{k}", getattr(self, k))
        _check(self.noise_std >= 0, "channel.noise_std", self.noise_std, "must be >= 0")
        _check(0.0 <= self.p_drop <= 1.0, "channel.p_drop", self.p_drop, "must be in [0, 1]")
        _check(0 <= self.max_delay <= 50, "channel.max_delay", self.max_delay, "must be in 0..50")
        _check(
            0.0 <= self.drift_start <= 1.0,
            "channel.drift_start",
            self.drift_start,
            "must be a fraction of the episode in [0, 1]",
        )


def _check_range(key: str, v: list, lo_bound: float = 0.0) -> None:
    _check(
        len(v) == 2 and all(math.isfinite(x) for x in v) and lo_bound <= v[0] <= v[1],
        key,
        list(v),
        f"needs [min, max] with {lo_bound:g} <= min <= max",
    )


@dataclass
class AttackConfig:
    """Cyber-attack parameters. ``name`` selects the type a single run applies.

    Timing: ``timing=random`` draws each episode's onset in ``[onset_min, onset_max]`` and
    duration in ``[duration_min, duration_max]`` (fractions of the episode);
    ``timing=fixed`` uses ``[start, end)``. Magnitudes: ``magnitudes=nominal`` applies
    ``rate``, ``gain``, ``bias``; ``magnitudes=random`` (what training uses, see
    ``train.magnitudes``) draws them per episode from ``rate_range``, ``gain_range`` and
    ``bias_range`` (the FDI bias with a random sign).
    """

    name: str = "none"
    timing: str = "random"  # random | fixed
    start: float = 0.5  # timing=fixed: k_a as a fraction of the episode
    end: float = 0.7  # timing=fixed: k_b
    onset_min: float = 0.3  # timing=random: onset ~ U[onset_min, onset_max]
    onset_max: float = 0.6
    duration_min: float = 0.1  # timing=random: duration ~ U[duration_min, duration_max]
    duration_max: float = 0.25
    target: str = "sensor"  # sensor | actuator
    rate: float = 0.1  # drift: bias slope per second
    gain: float = 20.0  # noise: std multiplier m of channel.noise_std
    bias: float = 0.5  # fdi: injected offset
    magnitudes: str = "nominal"  # nominal | random
    rate_range: list[float] = field(default_factory=lambda: [0.05, 0.2])
    gain_range: list[float] = field(default_factory=lambda: [10.0, 30.0])
    bias_range: list[float] = field(default_factory=lambda: [0.2, 0.8])  # |b|, either sign

    def __post_init__(self) -> None:
        _one_of("attack.name", self.name, ATTACKS)
        _one_of("attack.timing", self.timing, TIMINGS)
        _one_of("attack.target", self.target, ("sensor", "actuator"))
        _one_of("attack.magnitudes", self.magnitudes, MAGNITUDES)
        fracs = ("start", "end", "onset_min", "onset_max", "duration_min", "duration_max")
        for k in (*fracs, "rate", "gain", "bias"):
            _finite(f"attack.{k}", getattr(self, k))
        for k in fracs:
            v = getattr(self, k)
            _check(0.0 <= v <= 1.0, f"attack.{k}", v, "must be in [0, 1]")
        _check(
            self.start < self.end,
            "attack.start",
            self.start,
            f"must be < attack.end={self.end}",
        )
        for lo, hi in (("onset_min", "onset_max"), ("duration_min", "duration_max")):
            _check(
                getattr(self, lo) <= getattr(self, hi),
                f"attack.{lo}",
                getattr(self, lo),
                f"must be <= attack.{hi}={getattr(self, hi)} (the range is empty)",
            )
        _check(self.duration_min > 0, "attack.duration_min", self.duration_min, "must be > 0")
        _check(
            self.onset_max + self.duration_max <= 1.0,
            "attack.duration_max",
            self.duration_max,
            f"attack.onset_max + attack.duration_max = {self.onset_max + self.duration_max:g} "
            "runs past the end of the episode (must be <= 1)",
        )
        _check(self.gain >= 0, "attack.gain", self.gain, "must be >= 0")
        for k in ("rate_range", "gain_range", "bias_range"):
            _check_range(f"attack.{k}", getattr(self, k))

    def window_bounds(self, n_steps: int) -> tuple[int, int, int]:
        """``(earliest k_a, latest k_b, longest k_b - k_a)`` over the episodes, in steps."""
        if self.timing == "fixed":
            k_a, k_b = round(self.start * n_steps), round(self.end * n_steps)
            return k_a, k_b, k_b - k_a
        k_a = round(self.onset_min * n_steps)
        return (
            k_a,
            round((self.onset_max + self.duration_max) * n_steps),
            (round(self.duration_max * n_steps) + 1),
        )


@dataclass
class EpisodeConfig:
    """Episode length and the piecewise-constant reference, SPEC §4."""

    steps: int = 300
    ref_times: list[float] = field(default_factory=lambda: [0.0, 5.0])
    ref_values: list[float] = field(default_factory=lambda: [1.0, 2.0])

    def __post_init__(self) -> None:
        _check(self.steps >= 10, "episode.steps", self.steps, "must be >= 10")
        _check(
            len(self.ref_times) == len(self.ref_values) and len(self.ref_times) >= 1,
            "episode.ref_times",
            list(self.ref_times),
            "needs one time per entry of episode.ref_values (at least one)",
        )
        _check(
            self.ref_times[0] == 0.0
            and all(a < b for a, b in zip(self.ref_times, self.ref_times[1:])),
            "episode.ref_times",
            list(self.ref_times),
            "must start at 0.0 and increase strictly",
        )


@dataclass
class ControllerConfig:
    """Fields shared by every controller option."""

    name: str = MISSING
    action_scale: list[float] = field(default_factory=list)
    # how the action sets the parameters (cps_bench/controllers/action_modes.py):
    # increment (theta_k = clip(theta_{k-1} + a_k)) | residual (log theta_k = log theta_0 + c a_k)
    # | log_increment (mean-reverting increments of log theta)
    action_mode: str = "residual"
    residual_scale: list[float] = field(default_factory=list)  # c, per driven parameter
    revert: float = 0.05  # log_increment: pull of log theta back towards log theta_0 per step
    obs: str = "extended"  # extended | paper (cps_bench/controllers/features.py)

    def _check_action_scale(self, n: int) -> None:
        _check(
            len(self.action_scale) == n and all(a >= 0 for a in self.action_scale),
            "controller.action_scale",
            list(self.action_scale),
            f"needs {n} non-negative numbers",
        )

    def _check_action_mode(self, n_driven: int) -> None:
        _one_of("controller.action_mode", self.action_mode, ACTION_MODES)
        _one_of("controller.obs", self.obs, OBS_MODES)
        _check(
            len(self.residual_scale) == n_driven and all(c > 0 for c in self.residual_scale),
            "controller.residual_scale",
            list(self.residual_scale),
            f"needs {n_driven} positive numbers (one per parameter the residual action sets)",
        )
        _check(0.0 <= self.revert < 1.0, "controller.revert", self.revert, "must be in [0, 1)")


def _check_box(prefix: str, init: list, lo: list, hi: list, n: int, names: str) -> None:
    for key, v in (("_init", init), ("_min", lo), ("_max", hi)):
        _check(len(v) == n, f"controller.{prefix}{key}", list(v), f"needs {n} numbers ({names})")
    for i in range(n):
        _check(
            lo[i] < hi[i],
            f"controller.{prefix}_min",
            list(lo),
            f"each bound must be < controller.{prefix}_max={list(hi)}",
        )
        _check(
            lo[i] <= init[i] <= hi[i],
            f"controller.{prefix}_init",
            list(init),
            f"must lie within [{prefix}_min, {prefix}_max] = [{list(lo)}, {list(hi)}]",
        )


@dataclass
class PIDControllerConfig(ControllerConfig):
    """RL-PID / fixed PID, SPEC §5."""

    name: str = "pid"
    tuning: str = "manual"  # manual (gains_init) | simc (from the nominal model)
    gains_init: list[float] = field(default_factory=lambda: [1.0, 0.5, 0.05])
    gains_min: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    gains_max: list[float] = field(default_factory=lambda: [10.0, 10.0, 2.0])
    action_scale: list[float] = field(default_factory=lambda: [0.1, 0.1, 0.02])
    alpha_d: float = 0.2
    i_max: float = 10.0
    simc_tau_c: float = 1.0  # SIMC closed-loop time constant (s)
    residual_scale: list[float] = field(default_factory=lambda: [0.7, 0.7, 0.7])

    def __post_init__(self) -> None:
        _one_of("controller.tuning", self.tuning, ("manual", "simc"))
        _check_box("gains", self.gains_init, self.gains_min, self.gains_max, 3, "Kp, Ki, Kd")
        self._check_action_scale(3)
        self._check_action_mode(3)
        _check(0 < self.alpha_d <= 1, "controller.alpha_d", self.alpha_d, "must be in (0, 1]")
        _check(self.i_max > 0, "controller.i_max", self.i_max, "must be > 0")
        _check(self.simc_tau_c > 0, "controller.simc_tau_c", self.simc_tau_c, "must be > 0")


@dataclass
class MPCControllerConfig(ControllerConfig):
    """RL-MPC / fixed MPC, SPEC §6."""

    name: str = "mpc"
    ny: int = 20
    nu: int = 5
    w_init: list[float] = field(default_factory=lambda: [1.0, 0.1])
    w_min: list[float] = field(default_factory=lambda: [0.1, 0.01])
    w_max: list[float] = field(default_factory=lambda: [100.0, 10.0])
    action_scale: list[float] = field(default_factory=lambda: [1.0, 0.1])
    i_max: float = 10.0  # clamp of the running error integral used by reward=lya
    solver: str = "fast"  # fast (batched exact QP) | clarabel (direct) | cvxpy (reference)
    residual_scale: list[float] = field(default_factory=lambda: [2.0])  # on rho = w_du / w_y

    def __post_init__(self) -> None:
        _check(self.ny >= 1, "controller.ny", self.ny, "must be >= 1")
        _check(self.nu >= 1, "controller.nu", self.nu, "must be >= 1")
        _check(self.nu <= self.ny, "controller.nu", self.nu, f"must be <= controller.ny={self.ny}")
        _check_box("w", self.w_init, self.w_min, self.w_max, 2, "w_y, w_du")
        _check(
            self.w_min[0] > 0 and self.w_min[1] > 0,
            "controller.w_min",
            list(self.w_min),
            "weights must be > 0",
        )
        self._check_action_scale(2)
        self._check_action_mode(1)
        _one_of("controller.solver", self.solver, ("fast", "clarabel", "cvxpy"))


@dataclass
class AdaptiveControllerConfig(ControllerConfig):
    """Indirect self-tuning regulator (RLS + pole-placement PI), SPEC §7."""

    name: str = "adaptive"
    forgetting: float = 0.99
    p0: float = 100.0  # initial RLS covariance scale
    theta0: list[float] = field(default_factory=lambda: [0.9, 0.1])  # initial (a, b) guess
    cl_time_constant: float = 1.0  # desired closed-loop time constant (s)
    cl_damping: float = 1.0
    i_max: float = 10.0
    gain_max: float = 10.0  # designed kp, ki are clamped to [0, gain_max]
    dead_zone: float = 0.03  # RLS update only when |y_meas_k - y_meas_{k-1}| > dead_zone

    def __post_init__(self) -> None:
        _check(
            0 < self.forgetting <= 1, "controller.forgetting", self.forgetting, "must be in (0, 1]"
        )
        _check(self.p0 > 0, "controller.p0", self.p0, "must be > 0")
        _check(
            len(self.theta0) == 2, "controller.theta0", list(self.theta0), "needs 2 numbers (a, b)"
        )
        _check(
            self.cl_time_constant > 0,
            "controller.cl_time_constant",
            self.cl_time_constant,
            "must be > 0",
        )
        _check(self.cl_damping > 0, "controller.cl_damping", self.cl_damping, "must be > 0")
        _check(self.i_max > 0, "controller.i_max", self.i_max, "must be > 0")
        _check(self.gain_max > 0, "controller.gain_max", self.gain_max, "must be > 0")
        _check(self.dead_zone >= 0, "controller.dead_zone", self.dead_zone, "must be >= 0")
        _check(
            len(self.action_scale) == 0,
            "controller.action_scale",
            list(self.action_scale),
            "must be [] (the adaptive baseline has no learnable parameter)",
        )


@dataclass
class KoopmanControllerConfig(ControllerConfig):
    """EDMD-with-control model and MPC on the lifted model, SPEC §7."""

    name: str = "koopman"
    n_features: int = 6  # lifted dimension (polynomial + RBF features of y_meas)
    id_steps: int = 2000  # excitation samples collected through the channel
    id_episodes: int = 8
    ridge: float = 1e-6
    ny: int = 20
    nu: int = 5
    w: list[float] = field(default_factory=lambda: [1.0, 0.1])
    # excitation input range [lo, hi]; [] = [u_min, min(u_max, 4 / K)] (y over the lifting range)
    id_u_range: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        _check(self.n_features >= 1, "controller.n_features", self.n_features, "must be >= 1")
        _check(self.id_steps >= 50, "controller.id_steps", self.id_steps, "must be >= 50")
        _check(self.id_episodes >= 1, "controller.id_episodes", self.id_episodes, "must be >= 1")
        _check(self.ridge >= 0, "controller.ridge", self.ridge, "must be >= 0")
        _check(self.ny >= 1, "controller.ny", self.ny, "must be >= 1")
        _check(self.nu >= 1, "controller.nu", self.nu, "must be >= 1")
        _check(self.nu <= self.ny, "controller.nu", self.nu, f"must be <= controller.ny={self.ny}")
        _check(
            len(self.w) == 2 and min(self.w) > 0,
            "controller.w",
            list(self.w),
            "needs 2 positive weights (w_y, w_du)",
        )
        _check(
            len(self.id_u_range) == 0
            or (len(self.id_u_range) == 2 and self.id_u_range[0] < self.id_u_range[1]),
            "controller.id_u_range",
            list(self.id_u_range),
            "needs [] or [lo, hi] with lo < hi",
        )
        _check(
            len(self.action_scale) == 0,
            "controller.action_scale",
            list(self.action_scale),
            "must be [] (the Koopman baseline has fixed weights)",
        )


@dataclass
class RewardConfig:
    """Reward shape, regularisers and terminal reward, SPEC §8."""

    name: str = "lya"
    alpha: float = 2.0  # exp
    kappa: float = 10.0  # pro, lya
    lambda_i: float = 0.1  # lya
    alpha_err: float = 1.0  # lin
    beta_du: float = 0.1
    gamma_u: float = 1e-3
    r_win: float = 10.0
    r_fail: float = -10.0
    e_max: float = 0.5
    i_max: float = 10.0
    # pro, lya: r_perf = kappa (V_k - shaping_gamma V_{k+1}); 1.0 = the paper's difference
    shaping_gamma: float = 0.99
    cost: float = 10.0  # every shape: r -= cost * e_{k+1}^2, the tracking cost kept explicit
    du_penalty: str = (
        "square"  # beta_du |u_k - u_{k-1}| (abs) or beta_du (u_k - u_{k-1})^2 (square)
    )

    def __post_init__(self) -> None:
        _one_of("reward.name", self.name, REWARDS)
        _one_of("reward.du_penalty", self.du_penalty, ("abs", "square"))
        _check(
            0.0 < self.shaping_gamma <= 1.0,
            "reward.shaping_gamma",
            self.shaping_gamma,
            "must be in (0, 1]",
        )
        _check(self.cost >= 0, "reward.cost", self.cost, "must be >= 0")
        for k in (
            "alpha",
            "kappa",
            "lambda_i",
            "alpha_err",
            "beta_du",
            "gamma_u",
            "r_win",
            "r_fail",
            "e_max",
        ):
            _finite(f"reward.{k}", getattr(self, k))
        _check(self.e_max > 0, "reward.e_max", self.e_max, "must be > 0")
        _check(self.i_max > 0, "reward.i_max", self.i_max, "must be > 0")


@dataclass
class DetectorConfig:
    """Residual attack detector on the measurement path and its response (docs: README "Detection").

    ``threshold`` and ``sigma`` are calibrated per run on attack-free episodes (training
    seeds) for the target false-alarm rate ``far`` (alarm onsets per step); a positive
    value given by the user is used as is.
    """

    name: str = "none"  # none | chi2 | cusum
    response: str = "none"  # none | model: the controller sees the model estimate on alarm
    far: float = 1e-3  # target false-alarm onsets per step (x 600 = per minute at Ts = 0.1 s)
    window: int = 10  # chi2: residuals summed over the last `window` steps
    drift: float = 0.25  # cusum: drift parameter nu (half the shift to detect, in units of z)
    hold: int = 10  # the alarm clears after `hold` consistent steps in a row
    clear: float = 4.0  # while the alarm is on, a step with |z| < clear is consistent
    gain: float = 0.5  # observer gain L of the trusted estimate: x = p + L (y_meas - p)
    calib_episodes: int = 64  # attack-free episodes of the calibration (training seeds)
    threshold: float = 0.0  # 0: calibrate for `far`
    sigma: float = 0.0  # residual noise std; 0: calibrate (robust, from the same episodes)

    def __post_init__(self) -> None:
        _one_of("detector.name", self.name, DETECTORS)
        _one_of("detector.response", self.response, RESPONSES)
        for k in ("far", "drift", "threshold", "sigma"):
            _finite(f"detector.{k}", getattr(self, k))
        _check(0.0 < self.far < 1.0, "detector.far", self.far, "must be in (0, 1)")
        _check(self.window >= 1, "detector.window", self.window, "must be >= 1")
        _check(self.drift >= 0, "detector.drift", self.drift, "must be >= 0")
        _check(self.hold >= 1, "detector.hold", self.hold, "must be >= 1")
        _check(self.clear > 0, "detector.clear", self.clear, "must be > 0")
        _check(0 < self.gain <= 1, "detector.gain", self.gain, "must be in (0, 1]")
        _check(
            self.calib_episodes >= 1, "detector.calib_episodes", self.calib_episodes, "must be >= 1"
        )
        _check(
            self.threshold >= 0, "detector.threshold", self.threshold, "must be >= 0 (0: calibrate)"
        )
        _check(self.sigma >= 0, "detector.sigma", self.sigma, "must be >= 0 (0: calibrate)")
        _check(
            self.name != "none" or self.response == "none",
            "detector.response",
            self.response,
            "needs a detector (detector=chi2 or detector=cusum)",
        )


@dataclass
class TrainConfig:
    total_frames: int = 0
    num_envs: int = 16
    attacks: list[str] = field(default_factory=lambda: list(TRAINED_ATTACKS))
    magnitudes: str = "random"  # random: drawn per episode from attack.*_range | nominal
    resume: bool = False
    checkpoint_every: int = 10  # iterations
    progress: bool = True

    def __post_init__(self) -> None:
        _check(self.num_envs >= 1, "train.num_envs", self.num_envs, "must be >= 1")
        _check(
            len(self.attacks) >= 1,
            "train.attacks",
            list(self.attacks),
            "needs at least one of " + ", ".join(ATTACKS),
        )
        for a in self.attacks:
            _one_of("train.attacks", a, ATTACKS)
        _one_of("train.magnitudes", self.magnitudes, MAGNITUDES)
        _check(
            self.checkpoint_every >= 1,
            "train.checkpoint_every",
            self.checkpoint_every,
            "must be >= 1",
        )


@dataclass
class EvalConfig:
    episodes: int = 8
    scenarios: list[str] = field(default_factory=lambda: list(TRAINED_ATTACKS))
    heldout: list[str] = field(default_factory=lambda: list(HELDOUT))  # see cps_bench.scenarios
    seed_offset: int = 1_000_003  # evaluation seeds differ from training seeds
    timing_steps: int = 0  # steps timed at batch size 1 (0 = one full episode)

    def __post_init__(self) -> None:
        _check(self.episodes >= 1, "eval.episodes", self.episodes, "must be >= 1")
        _check(
            len(self.scenarios) >= 1,
            "eval.scenarios",
            list(self.scenarios),
            "needs at least one of " + ", ".join(ATTACKS),
        )
        for s in self.scenarios:
            _one_of("eval.scenarios", s, ATTACKS)
        for s in self.heldout:
            _one_of("eval.heldout", s, tuple(HELDOUT))
        _check(
            len(set(self.heldout)) == len(self.heldout),
            "eval.heldout",
            list(self.heldout),
            "lists a scenario twice",
        )


@dataclass
class KPIConfig:
    pre_window: float = 5.0
    post_delay: float = 3.0
    e_tol: float = 0.1
    mam_limits: list[float] = field(default_factory=lambda: [0.0, 4.0])

    def __post_init__(self) -> None:
        _check(self.pre_window > 0, "kpi.pre_window", self.pre_window, "must be > 0")
        _check(self.post_delay >= 0, "kpi.post_delay", self.post_delay, "must be >= 0")
        _check(self.e_tol > 0, "kpi.e_tol", self.e_tol, "must be > 0")
        _check(
            len(self.mam_limits) == 2 and self.mam_limits[0] < self.mam_limits[1],
            "kpi.mam_limits",
            list(self.mam_limits),
            "needs [P_min, P_max] with P_min < P_max",
        )


@dataclass
class TrackingConfig:
    uri: str = ""  # empty: sqlite:///<repo>/mlruns/mlflow.db
    experiment: str = "cps_bench"
    enabled: bool = True


@dataclass
class Config:
    seed: int = 0
    plant: PlantConfig = field(default_factory=PlantConfig)
    channel: ChannelConfig = field(default_factory=ChannelConfig)
    attack: AttackConfig = field(default_factory=AttackConfig)
    episode: EpisodeConfig = field(default_factory=EpisodeConfig)
    controller: Any = MISSING
    algo: Any = MISSING
    reward: RewardConfig = field(default_factory=RewardConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    kpi: KPIConfig = field(default_factory=KPIConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    debug: Any = None
    threads: int = 1  # torch intra-op threads per job

    def __post_init__(self) -> None:
        _check(self.seed >= 0, "seed", self.seed, "must be a non-negative integer")
        _check(self.threads >= 1, "threads", self.threads, "must be >= 1")
        _check_attack_windows(self)
        _check_algo(self)


def _check_window(cfg: Config, at: AttackConfig, replay: bool, where: str = "") -> None:
    """The attack window holds a step (and, for replay, a record of one window length).

    (Whether the pre- and post-attack windows of the KPIs fit is checked by the KPIs.)
    """
    N = cfg.episode.steps
    k_a, k_b, longest = at.window_bounds(N)
    if at.timing == "fixed":
        _check(
            k_a < k_b,
            "attack.end",
            at.end,
            f"the attack window must hold at least one step of episode.steps={N}{where}",
        )
    key = "attack.start" if at.timing == "fixed" else "attack.onset_min"
    if replay:
        _check(
            k_a >= longest,
            key,
            getattr(at, key[7:]),
            f"replay records one window length before the attack: the onset (step {k_a}) "
            f"must be >= the longest attack ({longest} steps){where}",
        )


def _check_attack_windows(cfg: Config) -> None:
    from dataclasses import replace

    used = {cfg.attack.name, *cfg.train.attacks, *cfg.eval.scenarios}
    _check_window(cfg, cfg.attack, "replay" in used)
    for name in cfg.eval.heldout:
        sc = HELDOUT[name]
        trained_on = name in cfg.train.attacks or (
            sc.attack in cfg.train.attacks and sc.attack not in TRAINED_ATTACKS
        )
        _check(
            not trained_on,
            "eval.heldout",
            name,
            f"is in train.attacks={list(cfg.train.attacks)}: a held-out attack must not be "
            "trained on",
        )
        try:
            at = replace(cfg.attack, name=sc.attack, **sc.fields)
            _check_window(cfg, at, sc.attack == "replay", f" (held-out scenario {name})")
        except ConfigError as exc:
            raise ConfigError(
                "eval.heldout",
                name,
                "cannot run with this attack config (leave it out of eval.heldout or "
                f"change the attack timing): {exc}",
            ) from None


CONTROLLER_SCHEMAS: dict[str, type] = {
    "pid": PIDControllerConfig,
    "mpc": MPCControllerConfig,
    "adaptive": AdaptiveControllerConfig,
    "koopman": KoopmanControllerConfig,
}

_ALGO_SCHEMAS: dict[str, type] = {}


def register_algo_schema(name: str, schema: type) -> None:
    """Agents register their hyper-parameter schema for ``algo=<name>``."""
    _ALGO_SCHEMAS[name] = schema
    ConfigStore.instance().store(group="algo", name=f"{name}_schema", node=schema)


@dataclass
class NoAlgoConfig:
    name: str = "none"


def _positive(prefix: str, obj: Any, *keys: str) -> None:
    for k in keys:
        v = getattr(obj, k)
        _check(v > 0, f"{prefix}.{k}", v, "must be > 0")


def _unit(prefix: str, obj: Any, *keys: str, closed: bool = True) -> None:
    for k in keys:
        v = getattr(obj, k)
        ok = 0.0 <= v <= 1.0 if closed else 0.0 < v < 1.0
        _check(ok, f"{prefix}.{k}", v, "must be in [0, 1]" if closed else "must be in (0, 1)")


def _check_hidden(key: str, hidden: list[int]) -> None:
    _check(
        len(hidden) >= 1 and all(h >= 1 for h in hidden),
        key,
        list(hidden),
        "needs at least one positive layer width",
    )


@dataclass
class PPOConfig:
    """PPO hyper-parameters (``algo=ppo``, cps_bench/agents/ppo.py).

    ``frames_per_batch`` is one collector batch over all ``train.num_envs`` episodes; the
    default 4800 = 16 envs x 300 steps, so every batch holds whole episodes. It must be a
    multiple of ``train.num_envs`` and of ``minibatch_size``.
    """

    name: str = "ppo"
    frames_per_batch: int = 4800
    minibatch_size: int = 1200
    epochs: int = 10
    lr: float = 3e-4
    anneal_lr: bool = True  # linear decay to 0 over the budget
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_epsilon: float = 0.2
    entropy_coef: float = 1e-3
    critic_coef: float = 0.5
    max_grad_norm: float = 0.5
    init_std: float = 0.5  # initial std of the Gaussian before the tanh (action units of 1)
    hidden: list[int] = field(default_factory=lambda: [64, 64])
    time_limit_terminal: bool = True  # the last step of an episode does not bootstrap
    compile: bool = False  # torch.compile the update step
    critic: str = "privileged"  # privileged (+ true error and attack flag) | actor_obs

    def __post_init__(self) -> None:
        _one_of("algo.critic", self.critic, CRITICS)
        _positive(
            "algo",
            self,
            "frames_per_batch",
            "minibatch_size",
            "epochs",
            "lr",
            "clip_epsilon",
            "max_grad_norm",
            "init_std",
        )
        _unit("algo", self, "gamma", "gae_lambda")
        _check(self.entropy_coef >= 0, "algo.entropy_coef", self.entropy_coef, "must be >= 0")
        _check(self.critic_coef > 0, "algo.critic_coef", self.critic_coef, "must be > 0")
        _check(
            self.frames_per_batch % self.minibatch_size == 0,
            "algo.minibatch_size",
            self.minibatch_size,
            f"must divide algo.frames_per_batch={self.frames_per_batch}",
        )
        _check_hidden("algo.hidden", self.hidden)


@dataclass
class DDPGConfig:
    """DDPG hyper-parameters (``algo=ddpg``, cps_bench/agents/ddpg.py).

    Each collector batch (``frames_per_batch`` over all ``train.num_envs`` episodes) is
    followed by ``updates_per_batch`` gradient steps on ``batch_size`` transitions sampled
    from the replay buffer, once ``warmup_frames`` have been collected. Exploration noise
    (``noise=ou`` or ``gaussian``) acts on the actor's output in [-1, 1] before it is scaled
    to the action bounds, and is annealed from ``noise_sigma`` to ``noise_sigma *
    noise_end`` over ``noise_anneal`` (a fraction of ``train.total_frames``).
    """

    name: str = "ddpg"
    frames_per_batch: int = 320
    updates_per_batch: int = 8
    batch_size: int = 256
    buffer_size: int = 200_000
    warmup_frames: int = 4800
    lr_actor: float = 1e-4
    lr_critic: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005  # SoftUpdate: target <- (1 - tau) target + tau online
    loss_function: str = "l2"  # critic regression: l2 | smooth_l1 (Huber)
    policy_delay: int = 1  # actor (and target) update every policy_delay critic updates
    # actor loss += action_l2 * mean(a^2), a in [-1, 1]: a pull towards the fixed controller
    action_l2: float = 1.0
    max_grad_norm: float = 1.0
    noise: str = "ou"  # ou | gaussian
    noise_sigma: float = 0.3
    noise_end: float = 0.1  # final noise as a fraction of noise_sigma
    noise_anneal: float = 0.8
    ou_theta: float = 0.15
    ou_dt: float = 0.1
    hidden: list[int] = field(default_factory=lambda: [64, 64])
    time_limit_terminal: bool = True  # the last step of an episode does not bootstrap
    checkpoint_buffer: bool = True  # save the replay buffer in checkpoint.pt (exact resume)
    critic: str = "privileged"  # privileged (+ true error and attack flag) | actor_obs
    # stored: normalised when collected (moving statistics) | sample: raw observations
    # stored, normalised with the statistics at sampling time | frozen: norm frozen after warm-up
    obs_norm: str = "sample"

    def __post_init__(self) -> None:
        _one_of("algo.critic", self.critic, CRITICS)
        _one_of("algo.obs_norm", self.obs_norm, ("stored", "sample", "frozen"))
        _positive(
            "algo",
            self,
            "frames_per_batch",
            "updates_per_batch",
            "batch_size",
            "buffer_size",
            "lr_actor",
            "lr_critic",
            "tau",
            "max_grad_norm",
            "noise_sigma",
            "ou_theta",
            "ou_dt",
        )
        _check(self.warmup_frames >= 0, "algo.warmup_frames", self.warmup_frames, "must be >= 0")
        _unit("algo", self, "gamma", "tau", "noise_end", "noise_anneal")
        _one_of("algo.noise", self.noise, ("ou", "gaussian"))
        _one_of("algo.loss_function", self.loss_function, ("l2", "smooth_l1"))
        _check(self.policy_delay >= 1, "algo.policy_delay", self.policy_delay, "must be >= 1")
        _check(self.action_l2 >= 0, "algo.action_l2", self.action_l2, "must be >= 0")
        _check(
            self.batch_size <= self.buffer_size,
            "algo.batch_size",
            self.batch_size,
            f"must be <= algo.buffer_size={self.buffer_size}",
        )
        _check_hidden("algo.hidden", self.hidden)


register_algo_schema("ppo", PPOConfig)
register_algo_schema("ddpg", DDPGConfig)


def _check_algo(cfg: Config) -> None:
    """Cross-checks between the algorithm and the training budget (needs both)."""
    algo = cfg.algo
    name = algo.get("name") if isinstance(algo, dict) else getattr(algo, "name", None)
    if name in (None, "none") or isinstance(algo, dict):
        return
    t = cfg.train
    _check(t.total_frames > 0, "train.total_frames", t.total_frames, f"must be > 0 for algo={name}")
    fpb = algo.frames_per_batch
    _check(
        fpb % t.num_envs == 0,
        "algo.frames_per_batch",
        fpb,
        f"must be a multiple of train.num_envs={t.num_envs} (episodes run in lockstep)",
    )
    _check(
        t.total_frames >= fpb,
        "train.total_frames",
        t.total_frames,
        f"must be >= algo.frames_per_batch={fpb}",
    )


def register_configs() -> None:
    """Put the schemas in Hydra's ConfigStore (idempotent)."""
    cs = ConfigStore.instance()
    cs.store(name="base_config", node=Config)
    cs.store(group="plant", name="plant_schema", node=PlantConfig)
    cs.store(group="channel", name="channel_schema", node=ChannelConfig)
    cs.store(group="attack", name="attack_schema", node=AttackConfig)
    cs.store(group="reward", name="reward_schema", node=RewardConfig)
    cs.store(group="detector", name="detector_schema", node=DetectorConfig)
    for name, schema in CONTROLLER_SCHEMAS.items():
        cs.store(group="controller", name=f"{name}_schema", node=schema)
    cs.store(group="algo", name="none_schema", node=NoAlgoConfig)
    for name, schema in _ALGO_SCHEMAS.items():
        cs.store(group="algo", name=f"{name}_schema", node=schema)


register_configs()


def to_object(cfg: DictConfig | Config) -> Config:
    """Turn a composed config into validated dataclasses; raise :class:`ConfigError`."""
    if isinstance(cfg, Config):
        return cfg
    try:
        obj = OmegaConf.to_object(cfg)
    except ConfigError:
        raise
    except Exception as exc:  # omegaconf wraps errors from __post_init__
        cause = exc.__cause__ or exc.__context__
        if isinstance(cause, ConfigError):
            raise cause from None
        raise
    if isinstance(obj, dict):  # composed without the base schema (tests building by hand)
        obj = Config(**{k: v for k, v in obj.items() if k in Config.__dataclass_fields__})
    ctrl = obj.controller
    if isinstance(ctrl, dict):
        name = ctrl.get("name")
        _one_of("controller", name, CONTROLLERS)
        obj.controller = CONTROLLER_SCHEMAS[name](**ctrl)
    algo = obj.algo
    if isinstance(algo, dict):
        name = algo.get("name")
        _one_of("algo", name, ALGOS)
        schema = _ALGO_SCHEMAS.get(name, NoAlgoConfig)
        obj.algo = schema(**algo)
        _check_algo(obj)
    return obj


CONF_DIR = Path(__file__).resolve().parents[1] / "conf"


def compose(
    overrides: list[str] | tuple[str, ...] = (), *, return_hydra: bool = False
) -> DictConfig:
    """Compose ``conf/config.yaml`` with ``overrides`` outside a Hydra app (tests, scripts)."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    if GlobalHydra.instance().is_initialized():
        GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return hydra_compose(
            config_name="config", overrides=list(overrides), return_hydra_config=return_hydra
        )


def load(overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Compose and validate: the typed config for ``overrides``."""
    return to_object(compose(overrides))
