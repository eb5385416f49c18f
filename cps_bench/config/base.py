"""The bottom of the configuration: the error type, the checks and the base schemas.

Every registered component (attack, reward, controller, algorithm) declares its config
schema as a dataclass deriving from one of the bases here, with its range checks in
``__post_init__`` next to its fields. A violation raises :class:`ConfigError`, whose
message is one line naming the key and what is allowed. This module imports nothing of
the project, so every layer can use it (the model is described in docs/model.md).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from typing import Any

from omegaconf import MISSING


class ConfigError(ValueError):
    """A configuration value is out of range or inconsistent; the message names the key."""

    def __init__(self, key: str, value: Any, allowed: str):
        self.key, self.value, self.allowed = key, value, allowed
        super().__init__(f"{key}={value!r} is not allowed: {allowed}")


_WARNED: set[str] = set()


def warn_once(message: str) -> None:
    """Print ``warning: <message>`` to stderr, once per process (a config is built many times)."""
    if message not in _WARNED:
        _WARNED.add(message)
        print(f"warning: {message}", file=sys.stderr, flush=True)


def check(ok: bool, key: str, value: Any, allowed: str) -> None:
    """Raise ``ConfigError(key, value, allowed)`` unless ``ok``."""
    if not ok:
        raise ConfigError(key, value, allowed)


def finite(key: str, value: float) -> None:
    check(math.isfinite(value), key, value, "must be a finite number")


def one_of(key: str, value: str, options: tuple[str, ...] | list[str]) -> None:
    check(value in options, key, value, "one of " + ", ".join(options))


def positive(prefix: str, obj: Any, *keys: str) -> None:
    """Each ``obj.<key>`` is > 0 (keys reported as ``<prefix>.<key>``)."""
    for k in keys:
        v = getattr(obj, k)
        check(v > 0, f"{prefix}.{k}", v, "must be > 0")


def unit(prefix: str, obj: Any, *keys: str) -> None:
    """Each ``obj.<key>`` lies in [0, 1]."""
    for k in keys:
        v = getattr(obj, k)
        check(0.0 <= v <= 1.0, f"{prefix}.{k}", v, "must be in [0, 1]")


def value_range(key: str, v: list, lo_bound: float = 0.0) -> None:
    """``v`` is ``[min, max]``, finite, with ``lo_bound <= min <= max``."""
    check(
        len(v) == 2 and all(math.isfinite(x) for x in v) and lo_bound <= v[0] <= v[1],
        key,
        list(v),
        f"needs [min, max] with {lo_bound:g} <= min <= max",
    )


def hidden_layers(key: str, hidden: list[int]) -> None:
    check(
        len(hidden) >= 1 and all(h >= 1 for h in hidden),
        key,
        list(hidden),
        "needs at least one positive layer width",
    )


def box(prefix: str, init: list, lo: list, hi: list, n: int, names: str) -> None:
    """``<prefix>_init/_min/_max`` are ``n`` numbers with ``min < max`` and init inside."""
    for key, v in (("_init", init), ("_min", lo), ("_max", hi)):
        check(len(v) == n, f"controller.{prefix}{key}", list(v), f"needs {n} numbers ({names})")
    for i in range(n):
        check(
            lo[i] < hi[i],
            f"controller.{prefix}_min",
            list(lo),
            f"each bound must be < controller.{prefix}_max={list(hi)}",
        )
        check(
            lo[i] <= init[i] <= hi[i],
            f"controller.{prefix}_init",
            list(init),
            f"must lie within [{prefix}_min, {prefix}_max] = [{list(lo)}, {list(hi)}]",
        )


CRITICS = ("actor_obs", "privileged")
ACTION_MODES = ("increment", "residual", "log_increment")
OBS_MODES = ("paper", "extended")
TIMINGS = ("random", "fixed")  # attack.timing (cps_bench.envs.timing)


def attack_window(start: float, end: float, n_steps: int) -> tuple[int, int]:
    """The attack window ``[k_a, k_b)`` in steps: ``k_a = round(start N)``, ``k_b = round(end N)``."""
    return round(start * n_steps), round(end * n_steps)


# --------------------------------------------------------------------------- base schemas


@dataclass
class AttackParams:
    """Base of an attack type's parameters (the fields it adds under ``attack.``).

    The parameters of every registered attack type sit side by side in the ``attack``
    node, because a training episode draws its type from a mix (``train.attacks``) and
    each type needs its own magnitudes. A type whose field names are already taken (a copy
    of ``drift`` with its own ``rate``) keeps them in its own node ``attack.<type>``
    (:func:`cps_bench.config.schema.attack_schema`).
    """


KNOWLEDGE = ("detector", "model", "none")
"""What an attacker may know of the defender (Teixeira et al. 2015's model knowledge):
``detector`` its statistic, threshold and nominal model, ``model`` the nominal plant model,
``none`` nothing."""


def knowledge(key: str, value: str, usable: tuple[str, ...], why: str) -> None:
    """``value`` is a knowledge (:data:`KNOWLEDGE`) the attack type can use (``usable``)."""
    one_of(key, value, KNOWLEDGE)
    check(
        value in usable,
        key,
        value,
        f"this attack cannot use it: one of {', '.join(usable)} ({why})",
    )


def open_unit(key: str, value: float) -> None:
    """``0 < value < 1``."""
    finite(key, value)
    check(0.0 < value < 1.0, key, value, "must be in (0, 1)")


@dataclass
class PlantParams:
    """Base of a plant's schema (``plant=<name>``); every plant declares ``Ts``, ``u_min``, ``u_max``.

    The fields are the plant's own (its module's schema): the base holds the name and the
    checks every plant shares (:meth:`check_common`, called by the subclass's
    ``__post_init__``).
    """

    name: str = MISSING
    # the setpoint range of episode.reference=random (inside the plant's output_range)
    r_range: list[float] = field(default_factory=lambda: [0.5, 2.5])

    def check_common(self, *keys: str) -> None:
        """``Ts > 0``, ``u_min < u_max``, ``r_range`` and every key in ``keys`` finite."""
        for k in ("Ts", "u_min", "u_max", *keys):
            finite(f"plant.{k}", getattr(self, k))
        check(self.Ts > 0, "plant.Ts", self.Ts, "must be > 0")
        check(
            self.u_min < self.u_max,
            "plant.u_min",
            self.u_min,
            f"must be < plant.u_max={self.u_max}",
        )
        self.check_r_range()

    def check_r_range(self) -> None:
        r = list(self.r_range)
        check(
            len(r) == 2 and all(math.isfinite(x) for x in r) and r[0] <= r[1],
            "plant.r_range",
            r,
            "needs [min, max] setpoints with min <= max",
        )


@dataclass
class RewardConfig:
    """Fields shared by every reward option: effort regularisers and the terminal reward.

    ``r_k = r_perf - beta_du |u_k - u_{k-1}| - gamma_u u_k²``, plus
    ``R_T = r_fail + (r_win - r_fail) max(0, 1 - min(1, |e_T| / e_max))`` at the last step;
    ``i_max`` clamps the running error integral that ``lya`` uses (docs/model.md, Rewards).
    """

    name: str = MISSING
    beta_du: float = 0.1
    gamma_u: float = 1e-3
    r_win: float = 10.0
    r_fail: float = -10.0
    e_max: float = 0.5
    i_max: float = 10.0
    # pro, lya: r_perf = kappa (V_k - shaping_gamma V_{k+1}); 1.0 = the paper's difference
    shaping_gamma: float = 0.99
    cost: float = 10.0  # every shape: r -= cost * e_{k+1}^2, the tracking cost kept explicit
    du_penalty: str = "square"  # beta_du |u_k - u_{k-1}| (abs) or beta_du (u_k - u_{k-1})^2

    def __post_init__(self) -> None:
        one_of("reward.du_penalty", self.du_penalty, ("abs", "square"))
        check(
            0.0 < self.shaping_gamma <= 1.0,
            "reward.shaping_gamma",
            self.shaping_gamma,
            "must be in (0, 1]",
        )
        check(self.cost >= 0, "reward.cost", self.cost, "must be >= 0")
        for k in ("beta_du", "gamma_u", "r_win", "r_fail", "e_max"):
            finite(f"reward.{k}", getattr(self, k))
        check(self.e_max > 0, "reward.e_max", self.e_max, "must be > 0")
        check(self.i_max > 0, "reward.i_max", self.i_max, "must be > 0")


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
    # the normalised time s_k = k/N in the agent's observation (the paper's; off: a policy
    # cannot schedule on the clock, docs/observations.md)
    obs_clock: bool = False
    # the MPC with the true output and plant parameters, no attack on its loop (the bound of
    # the optimality gap; cps_bench/controllers/oracle.py); every other controller refuses it
    oracle: bool = False
    # the offline search of controller.tuning=tuned | clock (cps_bench/controllers/search.py):
    # training episodes per candidate, grid points per parameter, finer rounds
    search_episodes: int = 16
    search_points: int = 9
    search_rounds: int = 2

    def check_plant(self, plant: Any, model: Any) -> None:
        """Cross-check against the configured plant (``cfg.plant``, its nominal model);
        raise :class:`ConfigError` if this controller cannot run on it."""

    def _check_search(self, tunings: tuple[str, ...]) -> None:
        one_of("controller.tuning", self.tuning, tunings)
        check(self.search_episodes >= 1, "controller.search_episodes", self.search_episodes,
              "must be >= 1")  # fmt: skip
        check(self.search_points >= 2, "controller.search_points", self.search_points,
              "must be >= 2")  # fmt: skip
        check(self.search_rounds >= 0, "controller.search_rounds", self.search_rounds,
              "must be >= 0")  # fmt: skip
        check(
            self.tuning == "manual" or not self.oracle,
            "controller.tuning",
            self.tuning,
            "not with controller.oracle=true (the oracle's weights are its own)",
        )

    def _check_action_mode(self, n_driven: int) -> None:
        one_of("controller.action_mode", self.action_mode, ACTION_MODES)
        one_of("controller.obs", self.obs, OBS_MODES)
        check(
            len(self.residual_scale) == n_driven and all(c > 0 for c in self.residual_scale),
            "controller.residual_scale",
            list(self.residual_scale),
            f"needs {n_driven} positive numbers (one per parameter the residual action sets)",
        )
        check(0.0 <= self.revert < 1.0, "controller.revert", self.revert, "must be in [0, 1)")

    def _check_action_scale(self, n: int) -> None:
        check(
            len(self.action_scale) == n and all(a >= 0 for a in self.action_scale),
            "controller.action_scale",
            list(self.action_scale),
            f"needs {n} non-negative numbers",
        )

    def _check_no_action(self, what: str) -> None:
        check(
            len(self.action_scale) == 0,
            "controller.action_scale",
            list(self.action_scale),
            f"must be [] ({what})",
        )


@dataclass
class AlgoConfig:
    """Fields shared by every algorithm option."""

    name: str = MISSING

    def check_budget(self, train: Any) -> None:
        """Cross-checks against ``cfg.train`` (needs both nodes; runs after both are built)."""


class CollectorAlgoConfig(AlgoConfig):
    """An algorithm that trains from collector batches of ``frames_per_batch`` frames.

    Subclasses are dataclasses that declare ``frames_per_batch``; the budget checks
    against ``cfg.train`` are here.
    """

    def check_budget(self, train: Any) -> None:
        fpb = self.frames_per_batch
        check(
            train.total_frames > 0,
            "train.total_frames",
            train.total_frames,
            f"must be > 0 for algo={self.name}",
        )
        check(
            fpb % train.num_envs == 0,
            "algo.frames_per_batch",
            fpb,
            f"must be a multiple of train.num_envs={train.num_envs} (episodes run in lockstep)",
        )
        check(
            train.total_frames >= fpb,
            "train.total_frames",
            train.total_frames,
            f"must be >= algo.frames_per_batch={fpb}",
        )
