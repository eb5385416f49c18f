"""What the agent meets: the training distribution and the evaluation scenarios.

**Training** (:func:`training_config`): every episode draws its attack type from
``train.attacks``, its window (``attack.timing``) and, with ``train.magnitudes=random``, its
magnitudes from ``attack.rate_range``, ``attack.gain_range``, ``attack.bias_range``.

An **in-distribution** scenario is an attack type of the training mix at its nominal
magnitudes (``attack.bias``, ``attack.rate``, ``attack.gain``) with the configured timing
(random windows by default). A **held-out** scenario is an attack the agent never meets in
training (:data:`HELDOUT`): a larger magnitude, a longer window, the actuator channel instead
of the sensor, or a new attack type (``replay``; the attacks that know the defender,
``stealthy``, ``stealthy_act`` and ``covert``, outside the default suite). Each is the run's attack config with a few
fields replaced; ``eval.heldout`` selects which ones the evaluation runs.

A **rung** of the magnitude ladder (``eval.magnitudes``, docs/robustness.md) is a scenario at a
multiple ``m`` of its magnitude: ``<scenario>@<m>x`` (:func:`rung_name`), the scenario's attack
config with its type's magnitude field (the registry's ``magnitude`` meta: ``attack.bias`` of
``fdi``, ``attack.rate`` of ``drift``, ...) and that field's ``*_range`` multiplied by ``m``
(:func:`scale_magnitude`). A type without a magnitude (``none``, ``dos``, ``replay``) has no
rungs.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any


@dataclass(frozen=True)
class Scenario:
    """One evaluation scenario: an attack type and the attack fields it changes.

    Args:
        name: the scenario's name (a ``kpis.csv`` row).
        attack: the attack type (``attack.name``).
        fields: attack config fields replaced for this scenario, e.g. ``{"bias": 1.0}``.
        description: one line for the docs and the report.
    """

    name: str
    attack: str
    fields: dict[str, Any] = field(default_factory=dict)
    description: str = ""
    heldout: bool = True
    default: bool = True  # in the default eval.heldout (DEFAULT_HELDOUT)


HELDOUT: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario("fdi_strong", "fdi", {"bias": 1.0}, "FDI with bias 1.0 (nominal 0.5)"),
        Scenario("drift_fast", "drift", {"rate": 0.3}, "drift at 0.3 /s (nominal 0.1 /s)"),
        Scenario(
            "fdi_long",
            "fdi",
            {"duration_min": 0.4, "duration_max": 0.4, "onset_max": 0.45, "start": 0.4, "end": 0.8},
            "nominal FDI for 40 % of the episode (onset in [onset_min, 0.45]; fixed: 0.4-0.8)",
        ),
        Scenario("drift_act", "drift", {"target": "actuator"}, "nominal drift on the input"),
        Scenario("noise_act", "noise", {"target": "actuator"}, "nominal noise on the input"),
        Scenario("dos_act", "dos", {"target": "actuator"}, "nominal DoS on the input"),
        Scenario("fdi_act", "fdi", {"target": "actuator"}, "nominal FDI on the input"),
        Scenario(
            "replay",
            "replay",
            {"onset_min": 0.3},
            "replay: the measurements of the window length before the attack, played back "
            "(onset in [0.3, onset_max]: a record of one window length must exist)",
        ),
        # the attacks that know the defender (docs/attacks.md): chosen in eval.heldout, not
        # in its default, so that the default suite (and its all_heldout row) stays as it was
        Scenario(
            "stealthy",
            "stealthy",
            {},
            "sensor bias 1.0 kept below half the detector's threshold (knows the detector)",
            default=False,
        ),
        Scenario(
            "stealthy_act",
            "stealthy",
            {"target": "actuator"},
            "input bias 1.0 kept below half the detector's threshold (knows the detector)",
            default=False,
        ),
        Scenario(
            "covert",
            "covert",
            {"target": "actuator"},
            "input bias 1.0 with the nominal model's response removed from the measurement",
            default=False,
        ),
    )
}
"""The held-out scenarios, by name (the choices of ``eval.heldout``)."""

DEFAULT_HELDOUT: tuple[str, ...] = tuple(n for n, s in HELDOUT.items() if s.default)
"""The default ``eval.heldout``."""


def get(name: str) -> Scenario:
    """The scenario ``name``: a held-out one, or an attack type at its nominal magnitudes."""
    if name in HELDOUT:
        return HELDOUT[name]
    return Scenario(name, name, {}, f"{name} at its nominal magnitudes", heldout=False)


def rung_name(name: str, m: float) -> str:
    """The ``kpis.csv`` name of scenario ``name`` at ``m`` times its magnitude: ``fdi@2x``."""
    return f"{name}@{float(m):g}x"


def parse_rung(name: str) -> tuple[str, float | None]:
    """``(scenario, m)`` of a rung's name (:func:`rung_name`); ``(name, None)`` for any other.

    The name as an MLflow metric key keeps (``@`` becomes ``_``: ``fdi_2x``) is read too.
    """
    if not name.endswith("x"):
        return name, None
    for sep in ("@", "_"):
        base, found, m = name[:-1].rpartition(sep)
        if found and base:
            try:
                value = float(m)
            except ValueError:
                continue
            if value > 0 and m.strip() == m:
                return base, value
    return name, None


def magnitude_field(attack: str) -> str | None:
    """The field of ``attack.`` that is the type's magnitude (``None``: the type has none)."""
    from cps_bench.config.registry import ATTACKS

    return ATTACKS[attack].meta.get("magnitude")


def scale_magnitude(attack, m: float):
    """The attack config ``attack`` with its type's magnitude and its ``*_range`` times ``m``
    (validated again by the dataclass); ``ValueError`` for a type without a magnitude."""
    key = magnitude_field(attack.name)
    if key is None:
        raise ValueError(f"attack type {attack.name} has no magnitude to scale")
    m = float(m)
    nested = attack.name in getattr(attack, "nested", ())  # its own node attack.<type>
    node = getattr(attack, attack.name) if nested else attack
    lo, hi = getattr(node, f"{key}_range")
    node = replace(node, **{key: getattr(node, key) * m, f"{key}_range": [lo * m, hi * m]})
    return replace(attack, **{attack.name: node}) if nested else node


def ladder(cfg, names) -> tuple[list[str], list[str]]:
    """``(rungs, skipped)``: the rung names of ``eval.magnitudes`` for the scenarios ``names``
    that have a magnitude (scenario-major, in the ladder's order), and those that have none."""
    rungs, skipped = [], []
    for name in names:
        sc = get(name)
        if magnitude_field(sc.attack) is None:
            skipped.append(name)
            continue
        rungs += [rung_name(name, m) for m in cfg.eval.magnitudes or ()]
    return rungs, skipped


def scenario_config(cfg, name: str):
    """``cfg`` with the attack of scenario ``name`` (validated again by the dataclasses).

    The result runs that one scenario: its ``eval.heldout`` is empty (the held-out scenarios
    were checked against the run's own attack config), and so is ``eval.magnitudes``. A rung
    (:func:`rung_name`) is its scenario's attack with the magnitude scaled.
    """
    base, m = parse_rung(name)
    sc = get(base)
    attack = replace(cfg.attack, name=sc.attack, **sc.fields)
    if m is not None:
        attack = scale_magnitude(attack, m)
    return replace(cfg, attack=attack, eval=replace(cfg.eval, heldout=[], magnitudes=None))


def training_config(cfg):
    """``cfg`` as the training env uses it: ``attack.magnitudes = train.magnitudes``."""
    if cfg.attack.magnitudes == cfg.train.magnitudes:
        return cfg
    return replace(cfg, attack=replace(cfg.attack, magnitudes=cfg.train.magnitudes))
