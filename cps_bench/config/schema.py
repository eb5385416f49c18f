"""The typed configuration, registered in Hydra's ConfigStore (docs/model.md has the model).

The schemas hold the defaults, the types and the range checks (``__post_init__``, next
to the fields); the option files under ``conf/<group>/`` only select a schema and name
the option, so a default is written once. Attacks, rewards, controllers and algorithms
are registered components (:mod:`cps_bench.config.registry`): each module declares its schema,
and this module turns the registries into ConfigStore nodes, so ``attack=<name>``,
``reward=<name>``, ... accept exactly what is registered. A typo in a key or a wrong
type fails when the config is composed; the range checks run when it is turned into
objects with :func:`to_object` and raise :class:`ConfigError` (one line naming the key).
"""

from __future__ import annotations

import math
import typing
from dataclasses import MISSING as NO_DEFAULT
from dataclasses import dataclass, field, fields, make_dataclass, replace
from pathlib import Path

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

from cps_bench.config.base import (
    ACTION_MODES,
    CRITICS,
    OBS_MODES,
    TIMINGS,
    AlgoConfig,
    AttackParams,
    ConfigError,
    ControllerConfig,
    PlantParams,
    RewardConfig,
    attack_window,
    check,
    finite,
    one_of,
)
from cps_bench.config.registry import (
    ALGOS,
    ATTACKS,
    CONTROLLERS,
    DISTURBANCES,
    PLANTS,
    REWARDS,
    load_all,
)
from cps_bench.config.scenarios import DEFAULT_HELDOUT, HELDOUT

REFERENCES = ("paper", "random")  # episode.reference (cps_bench.envs.reference)
MAGNITUDES = ("nominal", "random")
DETECTORS = ("none", "chi2", "cusum")
RESPONSES = ("none", "model", "isolate")

__all__ = [
    "ACTION_MODES",
    "ALGOS",
    "ATTACKS",
    "CONTROLLERS",
    "CRITICS",
    "OBS_MODES",
    "PLANTS",
    "REWARDS",
    "AlgoConfig",
    "AttackConfig",
    "Config",
    "ConfigError",
    "ControllerConfig",
    "RewardConfig",
    "compose",
    "load",
    "to_object",
]


@dataclass
class ChannelConfig:
    """Lossy network channel on the measurement path (docs/model.md, Channel)."""

    name: str = "lossy"
    enabled: bool = True  # channel=ideal sets this to false: y_meas = y
    noise_std: float = 0.01
    p_drop: float = 0.05
    max_delay: int = 2
    drift_start: float = 0.3
    drift_rate: float = 2e-4

    def __post_init__(self) -> None:
        for k in ("noise_std", "p_drop", "drift_start", "drift_rate"):
            finite(f"channel.{k}", getattr(self, k))
        check(self.noise_std >= 0, "channel.noise_std", self.noise_std, "must be >= 0")
        check(0.0 <= self.p_drop <= 1.0, "channel.p_drop", self.p_drop, "must be in [0, 1]")
        check(0 <= self.max_delay <= 50, "channel.max_delay", self.max_delay, "must be in 0..50")
        check(
            0.0 <= self.drift_start <= 1.0,
            "channel.drift_start",
            self.drift_start,
            "must be a fraction of the episode in [0, 1]",
        )


@dataclass
class EpisodeConfig:
    """Episode length and the reference schedule (docs/model.md, Episode).

    ``reference=random`` (the default): every episode draws a first setpoint and
    ``ref_changes`` changes at random times, levels in the plant's ``plant.r_range``;
    ``reference=paper``: the schedule ``ref_times`` / ``ref_values`` (the paper's step).
    """

    steps: int = 300
    reference: str = "random"  # random | paper
    ref_changes: int = 3  # reference=random: setpoint changes per episode
    ref_times: list[float] = field(default_factory=lambda: [0.0, 5.0])
    ref_values: list[float] = field(default_factory=lambda: [1.0, 2.0])

    def __post_init__(self) -> None:
        check(self.steps >= 10, "episode.steps", self.steps, "must be >= 10")
        one_of("episode.reference", self.reference, REFERENCES)
        check(
            0 <= self.ref_changes < self.steps,
            "episode.ref_changes",
            self.ref_changes,
            f"must be in 0..{self.steps - 1} (at most one change per step)",
        )
        check(
            len(self.ref_times) == len(self.ref_values) and len(self.ref_times) >= 1,
            "episode.ref_times",
            list(self.ref_times),
            "needs one time per entry of episode.ref_values (at least one)",
        )
        check(
            self.ref_times[0] == 0.0
            and all(a < b for a, b in zip(self.ref_times, self.ref_times[1:])),
            "episode.ref_times",
            list(self.ref_times),
            "must start at 0.0 and increase strictly",
        )


@dataclass
class AttackConfig:
    """The attack window, its target and (in the registered subclass) every type's parameters.

    ``name`` selects the type a single run applies; the training mix (``train.attacks``)
    and the evaluation suite (``eval.scenarios``, ``eval.heldout``) use other types, each
    with its own parameters from the same node (``attack.rate``, ``attack.gain``, ...; the
    class composed with those fields is :func:`attack_schema`). A type whose field names are
    taken keeps its parameters in its own node, ``attack.<type>.<field>`` (:attr:`nested`).

    Timing: ``timing=random`` draws each episode's onset in ``[onset_min, onset_max]`` and
    duration in ``[duration_min, duration_max]`` (fractions of the episode);
    ``timing=fixed`` uses ``[start, end)``. Magnitudes: ``magnitudes=nominal`` applies the
    types' nominal parameters; ``magnitudes=random`` (what training uses, see
    ``train.magnitudes``) draws them per episode from their ``*_range``.
    """

    # the types whose parameters live in their own node attack.<type> (set by attack_schema)
    nested: typing.ClassVar[frozenset[str]] = frozenset()

    name: str = "none"
    timing: str = "random"  # random | fixed
    start: float = 0.5  # timing=fixed: k_a as a fraction of the episode
    end: float = 0.7  # timing=fixed: k_b
    onset_min: float = 0.05  # timing=random: onset ~ U[onset_min, onset_max]
    onset_max: float = 0.6
    duration_min: float = 0.1  # timing=random: duration ~ U[duration_min, duration_max]
    duration_max: float = 0.25
    target: str = "sensor"  # sensor | actuator
    magnitudes: str = "nominal"  # nominal | random

    def __post_init__(self) -> None:
        ATTACKS.check("attack.name", self.name)
        one_of("attack.timing", self.timing, TIMINGS)
        one_of("attack.target", self.target, ("sensor", "actuator"))
        one_of("attack.magnitudes", self.magnitudes, MAGNITUDES)
        fracs = ("start", "end", "onset_min", "onset_max", "duration_min", "duration_max")
        for k in fracs:
            finite(f"attack.{k}", getattr(self, k))
            v = getattr(self, k)
            check(0.0 <= v <= 1.0, f"attack.{k}", v, "must be in [0, 1]")
        check(self.start < self.end, "attack.start", self.start, f"must be < attack.end={self.end}")
        for lo, hi in (("onset_min", "onset_max"), ("duration_min", "duration_max")):
            check(
                getattr(self, lo) <= getattr(self, hi),
                f"attack.{lo}",
                getattr(self, lo),
                f"must be <= attack.{hi}={getattr(self, hi)} (the range is empty)",
            )
        check(self.duration_min > 0, "attack.duration_min", self.duration_min, "must be > 0")
        check(
            self.onset_max + self.duration_max <= 1.0,
            "attack.duration_max",
            self.duration_max,
            f"attack.onset_max + attack.duration_max = {self.onset_max + self.duration_max:g} "
            "runs past the end of the episode (must be <= 1)",
        )
        targets = ATTACKS[self.name].meta.get("targets", ("sensor", "actuator"))  # types_for
        check(
            self.target in targets,
            "attack.target",
            self.target,
            f"attack={self.name} acts on {' and '.join(targets)} only",
        )
        for entry in ATTACKS.entries():
            self.params(entry.name)  # runs each type's checks

    def params(self, name: str) -> AttackParams:
        """The parameters of attack type ``name`` (its schema, checked; a type in
        :attr:`nested` keeps them in its own node ``attack.<name>``)."""
        if name in self.nested:
            return getattr(self, name)
        schema = ATTACKS[name].schema or AttackParams
        return schema(**{f.name: getattr(self, f.name) for f in fields(schema)})

    def window(self, n_steps: int) -> tuple[int, int]:
        """``(k_a, k_b)`` of ``timing=fixed`` for an episode of ``n_steps`` steps."""
        return attack_window(self.start, self.end, n_steps)

    def window_bounds(self, n_steps: int) -> tuple[int, int, int]:
        """``(earliest k_a, latest k_b, longest k_b - k_a)`` over the episodes, in steps."""
        if self.timing == "fixed":
            k_a, k_b = self.window(n_steps)
            return k_a, k_b, k_b - k_a
        k_a = round(self.onset_min * n_steps)
        return (
            k_a,
            round((self.onset_max + self.duration_max) * n_steps),
            (round(self.duration_max * n_steps) + 1),
        )


_ATTACK_SCHEMA: dict[int, type] = {}
_ATTACK_NODES: dict[str, type] = {}  # AttackNode_<type>: the node class of a namespaced type


def __getattr__(name: str):
    # ``cps_bench.config.schema.RegisteredAttackConfig`` names the class of the moment, so a
    # pickled config (a sweep job in a worker process) finds it.
    if name == "RegisteredAttackConfig":
        load_all()
        return attack_schema()
    if name.startswith("AttackNode_"):
        load_all()
        attack_schema()
        if name in _ATTACK_NODES:
            return _ATTACK_NODES[name]
    if name == "RegisteredDisturbanceConfig":
        load_all()
        return disturbance_schema()
    raise AttributeError(name)


def _builtin(entry) -> bool:
    module = getattr(entry.impl, "__module__", None) or ""
    return module == ATTACKS.package or module.startswith(ATTACKS.package + ".")


def _attack_node(name: str, schema: type) -> type:
    """``schema`` as the node ``attack.<name>``: its checks name ``attack.<name>.<field>``.

    A check of the schema names its key as if the field were flat (``attack.rate``); the
    node's ``__post_init__`` re-raises it with the key inside the node, so a copy of a
    built-in type works unchanged under another name.
    """
    own = {f.name for f in fields(schema)}
    prefix = f"attack.{name}."
    check_fields = getattr(schema, "__post_init__", None)

    def __post_init__(self) -> None:
        if check_fields is None:
            return
        try:
            check_fields(self)
        except ConfigError as exc:
            key = exc.key
            rest = key[len("attack.") :] if key.startswith("attack.") else ""
            if rest.split(".")[0].split("[")[0] in own:
                key = prefix + rest
            raise ConfigError(key, exc.value, exc.allowed) from None

    cls = make_dataclass(
        f"AttackNode_{name}", [], bases=(schema,), namespace={"__post_init__": __post_init__}
    )
    cls.__module__ = __name__
    cls.__doc__ = schema.__doc__
    return cls


def attack_schema() -> type:
    """:class:`AttackConfig` with the parameters of every registered attack type.

    A type's parameters are keys of ``attack.`` (``attack.rate``), unless one of them is
    already declared, by :class:`AttackConfig` or by another type (the package's own types
    first, then the others in the order they registered): then all of that type's parameters
    live in its own node, ``attack.<type>.<field>`` (:meth:`AttackConfig.params` reads them
    there), so a copy of a built-in type under another name works with the same field names.
    """
    cls = _ATTACK_SCHEMA.get(ATTACKS.version)
    if cls is None:
        entries = ATTACKS.entries()
        taken = dict.fromkeys(AttackConfig.__dataclass_fields__, "AttackConfig")
        nested: list[str] = []
        for entry in sorted(entries, key=lambda e: not _builtin(e)):  # stable: by order
            names = [f.name for f in fields(entry.schema or AttackParams)]
            if any(n in taken for n in names):
                nested.append(entry.name)
            else:
                taken.update(dict.fromkeys(names, entry.name))
        for name in nested:
            if name in taken:
                raise ValueError(
                    f"attack {name!r}: its parameters need their own node attack.{name} (a "
                    f"field name is taken), but {name!r} is a parameter of {taken[name]!r}"
                )
        extra, nodes = [], {}
        for entry in entries:
            schema = entry.schema or AttackParams
            if entry.name in nested:
                node = nodes[f"AttackNode_{entry.name}"] = _attack_node(entry.name, schema)
                extra.append((entry.name, node, field(default_factory=node)))
                continue
            hints = typing.get_type_hints(schema)
            for f in fields(schema):
                default = (
                    field(default_factory=f.default_factory)
                    if f.default_factory is not NO_DEFAULT
                    else field(default=f.default)
                )
                extra.append((f.name, hints[f.name], default))
        cls = make_dataclass("RegisteredAttackConfig", extra, bases=(AttackConfig,))
        cls.__module__ = __name__
        cls.__doc__ = AttackConfig.__doc__
        cls.nested = frozenset(nested)
        _ATTACK_SCHEMA.clear()
        _ATTACK_SCHEMA[ATTACKS.version] = cls
        _ATTACK_NODES.clear()
        _ATTACK_NODES.update(nodes)
    return cls


@dataclass
class DisturbanceConfig:
    """The process disturbances of every episode (docs/model.md, Disturbances).

    ``kinds`` are registered kinds (:data:`cps_bench.config.registry.DISTURBANCES`), summed; each
    kind's parameters are its own node ``disturbance.<kind>`` (the class composed with
    them is :func:`disturbance_schema`). The options of ``disturbance=`` select ``kinds``.
    """

    name: str = "load"
    kinds: list[str] = field(default_factory=lambda: ["step", "walk"])

    def __post_init__(self) -> None:
        for k in self.kinds:
            DISTURBANCES.check("disturbance.kinds", k)
        check(
            len(set(self.kinds)) == len(self.kinds),
            "disturbance.kinds",
            list(self.kinds),
            "lists a kind twice",
        )


_DISTURBANCE_SCHEMA: dict[int, type] = {}


def disturbance_schema() -> type:
    """:class:`DisturbanceConfig` with a node ``<kind>`` of each registered kind's schema."""
    cls = _DISTURBANCE_SCHEMA.get(DISTURBANCES.version)
    if cls is None:
        extra = [
            (e.name, e.schema, field(default_factory=e.schema))
            for e in DISTURBANCES.entries()
            if e.schema is not None
        ]
        cls = make_dataclass("RegisteredDisturbanceConfig", extra, bases=(DisturbanceConfig,))
        cls.__module__ = __name__
        cls.__doc__ = DisturbanceConfig.__doc__
        _DISTURBANCE_SCHEMA.clear()
        _DISTURBANCE_SCHEMA[DISTURBANCES.version] = cls
    return cls


@dataclass
class DetectorConfig:
    """Residual attack detector on the measurement path and its response (docs/usage.md, "Detection").

    ``threshold`` and ``sigma`` are calibrated per run on attack-free episodes (training
    seeds) for the target false-alarm rate ``far`` (alarm onsets per step); a positive
    value given by the user is used as is.
    """

    name: str = "none"  # none | chi2 | cusum
    # none | model: the controller sees the model estimate on alarm | isolate: the estimate
    # unless the alarm is found to come from the actuator (cps_bench/envs/isolation.py)
    response: str = "none"
    far: float = 1e-3  # target false-alarm onsets per step (x 600 = per minute at Ts = 0.1 s)
    window: int = 10  # chi2: residuals summed over the last `window` steps
    drift: float = 0.25  # cusum: drift parameter nu (half the shift to detect, in units of z)
    hold: int = 10  # the alarm clears after `hold` consistent steps in a row
    clear: float = 4.0  # while the alarm is on, a step with |z| < clear is consistent
    gain: float = 0.5  # observer gain L of the trusted estimate: x = p + L (y_meas - p)
    isolate_steps: int = 10  # response=isolate: steps of the alarm the decision takes
    isolate_level: float = 0.8  # |mean shadow innovation| (units of z) above: the actuator
    calib_episodes: int = 64  # attack-free episodes of the calibration (training seeds)
    threshold: float = 0.0  # 0: calibrate for `far`
    sigma: float = 0.0  # residual noise std; 0: calibrate (robust, from the same episodes)

    def __post_init__(self) -> None:
        one_of("detector.name", self.name, DETECTORS)
        one_of("detector.response", self.response, RESPONSES)
        for k in ("far", "drift", "threshold", "sigma"):
            finite(f"detector.{k}", getattr(self, k))
        check(0.0 < self.far < 1.0, "detector.far", self.far, "must be in (0, 1)")
        check(self.window >= 1, "detector.window", self.window, "must be >= 1")
        check(self.drift >= 0, "detector.drift", self.drift, "must be >= 0")
        check(self.hold >= 1, "detector.hold", self.hold, "must be >= 1")
        check(self.clear > 0, "detector.clear", self.clear, "must be > 0")
        check(0 < self.gain <= 1, "detector.gain", self.gain, "must be in (0, 1]")
        check(
            self.calib_episodes >= 1, "detector.calib_episodes", self.calib_episodes, "must be >= 1"
        )
        check(self.isolate_steps >= 2, "detector.isolate_steps", self.isolate_steps, "must be >= 2")
        finite("detector.isolate_level", self.isolate_level)
        check(self.isolate_level > 0, "detector.isolate_level", self.isolate_level, "must be > 0")
        check(
            self.threshold >= 0, "detector.threshold", self.threshold, "must be >= 0 (0: calibrate)"
        )
        check(self.sigma >= 0, "detector.sigma", self.sigma, "must be >= 0 (0: calibrate)")
        check(
            self.name != "none" or self.response == "none",
            "detector.response",
            self.response,
            "needs a detector (detector=chi2 or detector=cusum)",
        )


@dataclass
class TrainConfig:
    total_frames: int = 96_000  # budget of algo=ppo|ddpg (ignored by algo=none)
    num_envs: int = 16
    attacks: list[str] = field(default_factory=lambda: list(trained_attacks()))
    magnitudes: str = "random"  # random: drawn per episode from attack.*_range | nominal
    resume: bool = False
    checkpoint_every: int = 10  # iterations
    # ... and at least this many seconds of training after the last checkpoint (0: at every
    # checkpoint_every-th iteration); the last iteration always writes one
    checkpoint_interval_s: float = 60.0
    progress: bool = True

    def __post_init__(self) -> None:
        check(self.num_envs >= 1, "train.num_envs", self.num_envs, "must be >= 1")
        check(
            len(self.attacks) >= 1,
            "train.attacks",
            list(self.attacks),
            "needs at least one of " + ", ".join(ATTACKS.names()),
        )
        for a in self.attacks:
            ATTACKS.check("train.attacks", a)
        one_of("train.magnitudes", self.magnitudes, MAGNITUDES)
        check(
            self.checkpoint_every >= 1,
            "train.checkpoint_every",
            self.checkpoint_every,
            "must be >= 1",
        )
        check(
            self.checkpoint_interval_s >= 0,
            "train.checkpoint_interval_s",
            self.checkpoint_interval_s,
            "must be >= 0 (0: a checkpoint every train.checkpoint_every iterations)",
        )


@dataclass
class EvalConfig:
    episodes: int = 16
    # in-distribution: the training attacks at their nominal magnitudes, random timing
    scenarios: list[str] = field(default_factory=lambda: list(trained_attacks()))
    # see cps_bench.config.scenarios: the default suite leaves out the attacks that know the defender
    heldout: list[str] = field(default_factory=lambda: list(DEFAULT_HELDOUT))
    seed_offset: int = 1_000_003  # evaluation seeds differ from training seeds
    timing_steps: int = 0  # steps timed at batch size 1 (0 = one full episode)
    # the magnitude ladder (docs/robustness.md): every scenario with a magnitude also at these
    # multiples of it, rows <scenario>@<m>x; null or [] = none. Any: a wrong value gets the
    # one-line error of _check_magnitudes, not OmegaConf's
    magnitudes: typing.Any = None

    def __post_init__(self) -> None:
        check(self.episodes >= 1, "eval.episodes", self.episodes, "must be >= 1")
        _check_magnitudes(self)
        check(
            len(self.scenarios) >= 1,
            "eval.scenarios",
            list(self.scenarios),
            "needs at least one of " + ", ".join(ATTACKS.names()),
        )
        for s in self.scenarios:
            ATTACKS.check("eval.scenarios", s)
        for s in self.heldout:
            one_of("eval.heldout", s, tuple(HELDOUT))
        check(
            len(set(self.heldout)) == len(self.heldout),
            "eval.heldout",
            list(self.heldout),
            "lists a scenario twice",
        )


def _check_magnitudes(ev: EvalConfig) -> None:
    """``eval.magnitudes``: null, or a list of distinct finite numbers > 0 (a plain list)."""
    m = ev.magnitudes
    if m is None:
        return
    ok = isinstance(m, (list, tuple)) and all(
        isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0
        for x in m
    )
    shown = list(m) if isinstance(m, (list, tuple)) else m
    check(ok, "eval.magnitudes", shown,
          "null or a list of positive numbers (multiples of each attack's nominal magnitude), "
          "e.g. [0.25,0.5,1,2,4]")  # fmt: skip
    check(len(set(m)) == len(m), "eval.magnitudes", shown, "lists a magnitude twice")
    ev.magnitudes = [float(x) for x in m] or None


@dataclass
class KPIConfig:
    pre_window: float = 5.0
    post_delay: float = 3.0
    e_tol: float = 0.1
    mam_limits: list[float] = field(default_factory=lambda: [0.0, 4.0])

    def __post_init__(self) -> None:
        check(self.pre_window > 0, "kpi.pre_window", self.pre_window, "must be > 0")
        check(self.post_delay >= 0, "kpi.post_delay", self.post_delay, "must be >= 0")
        check(self.e_tol > 0, "kpi.e_tol", self.e_tol, "must be > 0")
        check(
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
    # a seed set: the seeds of one configuration in one process, batched (overrides ``seed``;
    # each seed gets its own job dir ``<job>/seed_<k>`` and MLflow run; docs/model.md, Seed sets)
    seeds: typing.Optional[list[int]] = None  # noqa: UP045  (OmegaConf needs Optional)
    plant: PlantParams = MISSING  # the registered plant's schema (plant=lpv by default)
    channel: ChannelConfig = field(default_factory=ChannelConfig)
    attack: AttackConfig = MISSING
    disturbance: DisturbanceConfig = MISSING
    episode: EpisodeConfig = field(default_factory=EpisodeConfig)
    controller: ControllerConfig = MISSING
    algo: AlgoConfig = MISSING
    reward: RewardConfig = MISSING
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    kpi: KPIConfig = field(default_factory=KPIConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    debug: typing.Any = None
    threads: int = 1  # torch intra-op threads per job

    def __post_init__(self) -> None:
        check(self.seed >= 0, "seed", self.seed, "must be a non-negative integer")
        check(self.threads >= 1, "threads", self.threads, "must be >= 1")
        _check_seeds(self)
        _check_attack_windows(self)
        _check_oracle(self)
        self.algo.check_budget(self.train)
        _check_plant(self)


def _check_seeds(cfg: Config) -> None:
    """``seeds``: null, or distinct non-negative integers; a set runs without a detector."""
    if cfg.seeds is None:
        return
    seeds = list(cfg.seeds)
    check(
        len(seeds) >= 1 and all(isinstance(s, int) and s >= 0 for s in seeds),
        "seeds",
        seeds,
        "null or a list of non-negative integers, e.g. [0,1,2,3,4]",
    )
    check(len(set(seeds)) == len(seeds), "seeds", seeds, "must not repeat a seed")
    check(
        cfg.detector.name == "none",
        "seeds",
        seeds,
        f"not with detector={cfg.detector.name} (each seed calibrates its own threshold): "
        "run one job per seed (seed=0,1,...)",
    )


def _check_plant(cfg: Config) -> None:
    """What cannot run on the configured plant stops here (one line naming the key)."""
    entry = PLANTS[cfg.plant.name]
    if type(cfg.plant) is not entry.schema:
        return  # plant.name=<other> on a node of another plant: _check_kinds says so
    cfg.controller.check_plant(cfg.plant, entry.impl.nominal_model(cfg.plant))
    lo, hi = entry.impl.output_range(cfg.plant)
    check(
        cfg.episode.reference != "random"
        or lo <= cfg.plant.r_range[0] <= cfg.plant.r_range[1] <= hi,
        "plant.r_range",
        list(cfg.plant.r_range),
        f"must lie in the outputs plant={cfg.plant.name} can hold at rest, [{lo:.4g}, {hi:.4g}] "
        "(its input bounds and parameter draws)",
    )
    check(
        cfg.detector.name == "none" or entry.meta.get("detector", False),
        "detector",
        cfg.detector.name,
        f"not with plant={cfg.plant.name}: the residual detector's model-error bound is "
        "derived for the first-order LPV plant (plant=lpv; docs/plants.md)",
    )


def trained_attacks() -> tuple[str, ...]:
    """The default training mix and in-distribution suite: the attacks not held out."""
    return ATTACKS.names(heldout=False)


def _check_window(cfg: Config, at: AttackConfig, replay: bool, where: str = "") -> None:
    """The attack window holds a step (and, for replay, a record of one window length).

    (Whether the pre- and post-attack windows of the KPIs fit is checked by the KPIs.)
    """
    N = cfg.episode.steps
    k_a, k_b, longest = at.window_bounds(N)
    if at.timing == "fixed":
        check(
            k_a < k_b,
            "attack.end",
            at.end,
            f"the attack window must hold at least one step of episode.steps={N}{where}",
        )
    key = "attack.start" if at.timing == "fixed" else "attack.onset_min"
    if replay:
        check(
            k_a >= longest,
            key,
            getattr(at, key[7:]),
            f"replay records one window length before the attack: the onset (step {k_a}) "
            f"must be >= the longest attack ({longest} steps){where}",
        )


def _check_oracle(cfg: Config) -> None:
    """``controller.oracle=true``: the fixed MPC only, without a detector (it sees the truth)."""
    if not cfg.controller.oracle:
        return
    from cps_bench.controllers.oracle import ORACLE_CONTROLLERS, has_true_model

    name, algo, det = cfg.controller.name, cfg.algo.name, cfg.detector.name
    allowed = "|".join(ORACLE_CONTROLLERS)
    key = "controller.oracle"
    check(name in ORACLE_CONTROLLERS, key, True,
          f"only controller={allowed} has an oracle (got controller={name})")  # fmt: skip
    check(algo == "none", key, True,
          f"the oracle is a fixed baseline: needs algo=none (got algo={algo})")  # fmt: skip
    check(det == "none", key, True,
          f"the oracle reads the true output: needs detector=none (got detector={det})")  # fmt: skip
    check(has_true_model(cfg.plant), key, True, "the plant provides no true model for the oracle")


def _check_attack_windows(cfg: Config) -> None:
    used = {cfg.attack.name, *cfg.train.attacks, *cfg.eval.scenarios}
    _check_window(cfg, cfg.attack, "replay" in used)
    for name in cfg.eval.heldout:
        sc = HELDOUT[name]
        trained_on = name in cfg.train.attacks or (
            sc.attack in cfg.train.attacks and sc.attack not in trained_attacks()
        )
        check(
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


# --------------------------------------------------------------------------- ConfigStore

CONF_DIR = Path(__file__).resolve().parents[2] / "conf"

_STORED: list[tuple[int, ...]] = []


def _versions() -> tuple[int, ...]:
    return tuple(r.version for r in (ATTACKS, REWARDS, CONTROLLERS, ALGOS, PLANTS, DISTURBANCES))


def register_configs() -> None:
    """Put the schemas of every registered component in Hydra's ConfigStore.

    Idempotent; it runs again when a registry has changed (a component registered at
    run time, e.g. by a test), so the new option composes.
    """
    load_all()
    if _STORED and _STORED[0] == _versions():
        return
    cs = ConfigStore.instance()
    cs.store(name="base_config", node=Config)
    cs.store(group="channel", name="channel_schema", node=ChannelConfig)
    cs.store(group="detector", name="detector_schema", node=DetectorConfig)
    schema = attack_schema()
    cs.store(group="attack", name="attack_schema", node=schema)
    for entry in ATTACKS.entries():
        if not (CONF_DIR / "attack" / f"{entry.name}.yaml").exists():
            cs.store(group="attack", name=entry.name, node=schema(name=entry.name))
    dschema = disturbance_schema()
    cs.store(group="disturbance", name="disturbance_schema", node=dschema)
    for entry in DISTURBANCES.entries():
        if not (CONF_DIR / "disturbance" / f"{entry.name}.yaml").exists():
            # a kind without a yaml file: the option of that kind alone
            cs.store(group="disturbance", name=entry.name,
                     node=dschema(name=entry.name, kinds=[entry.name]))  # fmt: skip
    groups = (("reward", REWARDS), ("controller", CONTROLLERS), ("algo", ALGOS), ("plant", PLANTS))
    for group, reg in groups:
        for entry in reg.entries():
            cs.store(group=group, name=f"{entry.name}_schema", node=entry.schema)
            if not (CONF_DIR / group / f"{entry.name}.yaml").exists():
                # an option without a yaml file (its module is all there is): the schema itself
                cs.store(group=group, name=entry.name, node=entry.schema)
    _STORED[:] = [_versions()]


KINDS = (("controller", CONTROLLERS), ("algo", ALGOS), ("reward", REWARDS), ("plant", PLANTS))


def _check_kinds(obj: Config) -> None:
    """Each registered node is the schema of its ``name`` (``reward.name=x`` alone is not)."""
    for kind, reg in KINDS:
        node = getattr(obj, kind)
        want = reg[node.name].schema
        if type(node) is not want:
            raise ConfigError(
                f"{kind}.name", node.name, f"select the option with {kind}={node.name}"
            )


def _unwrap(exc: Exception) -> Exception:
    cause = exc.__cause__ or exc.__context__
    return cause if isinstance(cause, ConfigError) else exc


def to_object(cfg: DictConfig | Config) -> Config:
    """Turn a composed config into validated dataclasses; raise :class:`ConfigError`."""
    if isinstance(cfg, Config):
        return cfg
    register_configs()
    for kind, reg in KINDS:
        node = cfg.get(kind)
        if isinstance(node, DictConfig) and "name" in node:
            reg.check(kind, node.name)
    try:
        obj = OmegaConf.to_object(cfg)
    except ConfigError:
        raise
    except Exception as exc:  # omegaconf wraps errors from __post_init__
        err = _unwrap(exc)
        if err is exc:
            raise
        raise err from None
    _check_kinds(obj)
    return obj


PRECHECKED: set[tuple[str, ...]] = set()
"""The jobs (override lists) that ``python -m cps_bench.run -m`` composed and found good in
this process (:func:`cps_bench.runner.cli.precheck`): the grids sweeper does not compose them once
more before launching them."""


def compose(
    overrides: list[str] | tuple[str, ...] = (), *, return_hydra: bool = False
) -> DictConfig:
    """Compose ``conf/config.yaml`` with ``overrides`` outside a Hydra app (tests, scripts)."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    register_configs()
    if GlobalHydra.instance().is_initialized():
        GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return hydra_compose(
            config_name="config", overrides=list(overrides), return_hydra_config=return_hydra
        )


def load(overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Compose and validate: the typed config for ``overrides``."""
    return to_object(compose(overrides))
