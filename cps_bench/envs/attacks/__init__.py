"""Cyber-attacks as a TorchRL transform, on the sensor or the actuator path.

Each attack type is one module of this package that registers itself in
:data:`cps_bench.config.registry.ATTACKS` with its parameter schema (the fields it adds under
``attack.``) and an :class:`AttackEffect` subclass; :class:`Attack` applies the effect of
each episode's type inside the window. The model is in docs/model.md (Attacks).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, ClassVar

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import Bounded, Categorical, Composite
from torchrl.envs import Transform

from cps_bench.config.base import AttackParams
from cps_bench.config.registry import ATTACKS
from cps_bench.envs.draws import Draws
from cps_bench.envs.state import FreshOnLoad, partial_reset
from cps_bench.envs.step import Component
from cps_bench.envs.timing import AttackTiming

if TYPE_CHECKING:
    from cps_bench.envs.detector import ResidualModel
    from cps_bench.envs.plants import LinearModel


TARGETS = ("sensor", "actuator")


def types_for(target: str) -> tuple[str, ...]:
    """The registered attack types that can act on ``target`` (their ``targets`` meta,
    default both): ``covert`` injects on the input, so it needs an actuator target."""
    return tuple(n for n in ATTACKS.names() if target in ATTACKS[n].meta.get("targets", TARGETS))


@dataclass(frozen=True)
class AttackContext:
    """What an effect may use besides its own parameters.

    Args:
        n_steps: episode length N.
        Ts: sampling time.
        noise_std: σ_n of the channel.
        num_envs: batch size.
        draws: the environment's source of randomness.
        in_mix: the type is one of the episode mix.
        name: the type's registered name; its draws are the stream ``attack.<name>``.
        target: ``sensor`` or ``actuator``.
        defender: the run's detector, one step of it (``None``: the run has none); what an
            attacker that knows the detector replicates.
        model: the plant's nominal model (what an attacker that knows the model uses).
        u_bounds: the plant's input bounds ``(u_min, u_max)``.
    """

    n_steps: int
    Ts: float
    noise_std: float
    num_envs: int
    draws: Draws
    in_mix: bool
    name: str = ""
    target: str = "sensor"
    defender: ResidualModel | None = None
    model: LinearModel | None = None
    u_bounds: tuple[float, float] = (-float("inf"), float("inf"))


class AttackEffect(FreshOnLoad, nn.Module):
    """One attack type acting on the episodes of the batch that carry it.

    Subclasses implement :meth:`draw` (magnitudes drawn at a reset with
    ``attack.magnitudes=random``), :meth:`begin` (per-episode set-up at a reset) and
    :meth:`apply` (the corrupted value inside the window). State that lives across steps
    is kept in registered buffers, so it is part of the environment's ``state_dict``.

    Args:
        params: the type's parameters (its registered schema).
        ctx: window, sampling time, channel noise, batch size and randomness.
    """

    corrupts: ClassVar[bool] = True  # False: the type never marks the window active
    # True: the effect also sees the other path (the command on a sensor target, the
    # measurement on an actuator target): :meth:`command`, :meth:`sense`
    watches: bool = False

    def __init__(self, params: AttackParams, ctx: AttackContext):
        super().__init__()
        self.params = params
        self.ctx = ctx
        self.dtype = ctx.draws.dtype
        self.draws = ctx.draws

    def draw_name(self, what: str) -> str:
        """The name of this type's draw ``what``: stream ``attack.<type>`` (its own)."""
        return f"attack.{self.ctx.name}.{what}"

    def uniform(self, what: str, lo_hi) -> torch.Tensor:
        """``U(lo, hi)`` for the whole batch, float64 (a magnitude drawn at a reset)."""
        x = self.draws.uniform(self.draw_name(what), (self.ctx.num_envs,)).double()
        return lo_hi[0] + (lo_hi[1] - lo_hi[0]) * x

    def draw(self, reset: torch.Tensor | None) -> None:
        """With ``attack.magnitudes=random``: new magnitudes for the episodes in ``reset``."""

    def begin(self, mine: torch.Tensor, reset: torch.Tensor | None) -> None:
        """At a reset: ``mine`` marks the episodes ([B] bool) that now carry this type."""

    def apply(
        self,
        out: torch.Tensor,
        *,
        value: torch.Tensor,
        k: torch.Tensor,
        k_a: torch.Tensor,
        k_b: torch.Tensor,
        window: torch.Tensor,
        at_start: torch.Tensor,
    ) -> torch.Tensor:
        """``out`` with this type's effect on its episodes inside ``window`` ([B] each).

        ``value`` is the uncorrupted value, ``[k_a, k_b)`` each episode's window and
        ``at_start`` marks the episodes at ``k = k_a``.
        An episode carries one type, so an additive effect is zero on the others.
        Called at every step (and reset) for the types of the episode mix only.
        """
        return out

    def command(self, k: torch.Tensor, u: torch.Tensor) -> None:
        """Sensor target, ``watches``: the command ``u`` ([B]) sent to the plant at step ``k``."""

    def sense(
        self, out: torch.Tensor, *, value: torch.Tensor, k: torch.Tensor, window: torch.Tensor,
        reset: torch.Tensor | None,
    ) -> torch.Tensor:  # fmt: skip
        """Actuator target, ``watches``: the measurement after the channel (``value``) as the
        defender will receive it (``out``, corrected or not). ``reset`` marks the restarted
        episodes at a reset (all of them: a tensor of ``True``), else ``None``."""
        return out


class Attack(Component, FreshOnLoad, Transform):
    """Corrupts the measurement (or the input) inside the window ``[k_a, k_b)``.

    Each episode carries one attack type: fixed (``types`` of length one) or drawn
    uniformly from ``types`` at every reset (the training mix), and its own window
    ``[k_a, k_b)`` (:class:`~cps_bench.envs.timing.AttackTiming`, ``attack.timing``).
    With ``attack.magnitudes=random`` every reset draws each type's magnitudes of the mix
    (for the whole batch, each type from its own stream). The effects of the mix's types are
    applied in the registry's order, each on its own episodes.

    With ``target="sensor"`` it rewrites ``"y_meas"`` after the channel; with
    ``target="actuator"`` it rewrites the plant input (``"action"`` on the inverse
    path). Either way it writes the ground truth ``("attack", "active")`` and
    ``("attack", "id")`` (the type's position in the registry) for the step of the
    observation.

    Args:
        cfg: attack parameters (window, target, every type's magnitudes).
        types: attack types to use; one is drawn per episode.
        n_steps: episode length N.
        Ts: sampling time.
        noise_std: σ_n of the channel (the noise attack scales it by ``cfg.gain``).
        num_envs: batch size.
        draws: source of randomness.
        groups: one attack config per group of ``num_envs / len(groups)`` consecutive
            episodes (several scenarios in one env): group ``j`` carries type
            ``groups[j].name`` with ``groups[j]``'s magnitudes and window parameters, as
            ``Attack(groups[j], types=[groups[j].name], ...)`` gives its episodes; ``cfg``
            and ``types`` are then ignored. The groups share the target and the timing mode;
            a type that draws every step draws for every group from its own stream, which
            no other component reads, so the other groups see what their own envs see.
        defender: the run's detector step (:class:`~cps_bench.envs.detector.ResidualModel`),
            ``None`` without a detector; for the types that know it.
        model: the plant's nominal model; for the types that know it.
        u_bounds: the plant's input bounds.
    """

    def __init__(
        self,
        cfg,
        *,
        types: list[str] | tuple[str, ...],
        n_steps: int,
        Ts: float,
        noise_std: float,
        num_envs: int,
        draws: Draws,
        groups: list | tuple | None = None,
        defender: Any = None,
        model: Any = None,
        u_bounds: tuple[float, float] = (-float("inf"), float("inf")),
    ):
        if groups:
            cfg, types = groups[0], list(dict.fromkeys(g.name for g in groups))
        actuator = cfg.target == "actuator"
        super().__init__(
            in_keys=["y_meas"],
            out_keys=["y_meas"],
            in_keys_inv=["action"] if actuator else [],
            out_keys_inv=["action"] if actuator else [],
        )
        unknown = [t for t in types if t not in ATTACKS]
        if unknown or not types:
            raise ValueError(
                f"attack types {list(types)} must be a non-empty subset of {ATTACKS.names()}"
            )
        wrong = [t for t in types if t not in types_for(cfg.target)]
        if wrong:
            raise ValueError(f"attack types {wrong} cannot act on attack.target={cfg.target}")
        self.actuator = actuator
        # the oracle's input is not attacked: the effect is computed (its draws are taken,
        # its window flagged) but the commanded input reaches the plant unaltered
        self.protect_actuator = False
        self.draws = draws
        self.num_envs = B = int(num_envs)
        self.timing = AttackTiming(cfg, n_steps=n_steps, num_envs=B, draws=draws)
        self.random_magnitudes = cfg.magnitudes == "random"
        self.types = tuple(types)
        self.n_types = len(ATTACKS.names())
        names = ATTACKS.names()
        self.effect_ids = list(range(len(names)))
        self.effects = nn.ModuleList(
            ATTACKS[n].impl(
                cfg.params(n),
                AttackContext(
                    int(n_steps),
                    float(Ts),
                    float(noise_std),
                    B,
                    draws,
                    n in self.types,
                    n,
                    cfg.target,
                    defender,
                    model,
                    tuple(u_bounds),
                ),  # fmt: skip
            )
            for n in names
        )
        # the types of the mix: only their effects act (an effect outside it carries no
        # episode, so applying it would change nothing but its own unread state)
        self._mix_effects = [eff for eff in self.effects if eff.ctx.in_mix]
        self._watchers = [eff for eff in self._mix_effects if eff.watches]
        self.register_buffer("_type_ids", torch.tensor([ATTACKS.index(t) for t in self.types]))
        self.register_buffer("ids", torch.zeros(B, dtype=torch.int64))
        self.register_buffer("attacked", torch.zeros(B, dtype=torch.bool))
        self._episode_ids: torch.Tensor | None = None  # fixed per-episode types (groups)
        if groups:
            self._set_groups(list(groups))
        first = self._episode_ids if groups else torch.full((B,), int(self._type_ids[0]))
        self._set_ids(first.to(torch.int64), None)

    def _set_groups(self, groups: list) -> None:
        """Each group's type, magnitudes and window parameters on its episodes."""
        B, G = self.num_envs, len(groups)
        if B % G:
            raise ValueError(f"Attack: {B} episodes do not split into {G} groups")
        per = B // G
        for key in ("target", "timing", "magnitudes"):
            values = {getattr(g, key) for g in groups}
            if len(values) > 1:
                raise ValueError(f"Attack groups: attack.{key} must be the same, got {values}")
        ids = torch.empty(B, dtype=torch.int64)
        for j, g in enumerate(groups):
            rows = slice(j * per, (j + 1) * per)
            ids[rows] = ATTACKS.index(g.name)
            self.timing.set_rows(rows, g)
            for n, eff in zip(ATTACKS.names(), self.effects):
                ctx = replace(eff.ctx, in_mix=n in self.types)
                own = ATTACKS[n].impl(g.params(n), ctx)  # this group's magnitudes
                for name, buf in own.named_buffers():
                    eff.get_buffer(name)[rows] = buf[rows]
        self._episode_ids = ids

    def _set_ids(self, ids: torch.Tensor, reset: torch.Tensor | None) -> None:
        """Per-episode attack ids; each effect sets up its own episodes."""
        self.ids = ids
        attacked = torch.zeros_like(self.attacked)
        for i, eff in zip(self.effect_ids, self.effects):
            mine = ids == i
            eff.begin(mine, reset)
            if eff.corrupts:
                attacked = attacked | mine
        self.attacked = attacked

    @property
    def k_a(self) -> torch.Tensor:
        """First attacked step of each episode ([B])."""
        return self.timing.k_a

    @property
    def k_b(self) -> torch.Tensor:
        """First step after the attack of each episode ([B])."""
        return self.timing.k_b

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        B = observation_spec.shape
        observation_spec["attack"] = Composite(
            active=Categorical(2, B, dtype=torch.bool),
            id=Bounded(0, self.n_types - 1, B, dtype=torch.int64),
            shape=B,
        )
        return observation_spec

    def corrupt(self, k: torch.Tensor, value: torch.Tensor, mask: torch.Tensor | None = None):
        """The attacked version of ``value`` at step ``k``, and the active flag."""
        k_a, k_b = self.timing.k_a, self.timing.k_b
        window = self.timing.window(k)
        at_start = k == k_a
        if mask is not None:
            at_start = at_start & mask
        out = value
        for eff in self._mix_effects:
            out = eff.apply(
                out, value=value, k=k, k_a=k_a, k_b=k_b, window=window, at_start=at_start
            )
        return out, window & self.attacked

    def observed(self, k: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The measurement path at step ``k``: ``(y_meas, active)``.

        A sensor attack corrupts ``y`` (``"y_meas"`` after the channel); an actuator attack
        leaves it and only flags its window.
        """
        if self.actuator:
            window = self.timing.window(k)
            out = y
            for eff in self._watchers:
                out = eff.sense(out, value=y, k=k, window=window, reset=None)
            return out, window & self.attacked
        return self.corrupt(k, y)

    def commanded(self, k: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The plant input path at step ``k``: ``u`` (any shape of ``[B]`` elements) as the
        plant receives it (an actuator attack corrupts it unless ``protect_actuator``)."""
        if not self.actuator:
            for eff in self._watchers:
                eff.command(k, u.reshape(self.num_envs))
            return u
        u_att, _ = self.corrupt(k, u.reshape(self.num_envs))
        return u if self.protect_actuator else u_att.reshape(u.shape)

    def _flags(self, td: TensorDictBase, k: torch.Tensor, active: torch.Tensor | None = None):
        if active is None:
            active = self.timing.window(k) & self.attacked
        td.set(("attack", "active"), active)
        td.set(("attack", "id"), self.ids)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        k = next_tensordict.get(("plant", "k"))
        y, active = self.observed(k, next_tensordict.get("y_meas"))
        if not self.actuator or self._watchers:  # an actuator attack may correct the sensor
            next_tensordict.set("y_meas", y)
        self._flags(next_tensordict, k, active)
        return next_tensordict

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not self.actuator:
            if self._watchers:
                self.commanded(tensordict.get(("plant", "k")), tensordict.get("action"))
            return tensordict
        u = self.commanded(tensordict.get(("plant", "k")), tensordict.get("action"))
        tensordict.set("action", u)
        return tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        mask = partial_reset(tensordict, self.num_envs)
        if self._episode_ids is not None:  # groups: each episode's type is fixed
            new_ids = self._episode_ids
        elif len(self.types) > 1:
            pick = self.draws.integers("attack.type", len(self.types), (self.num_envs,))
            new_ids = self._type_ids[pick]
        else:
            new_ids = self._type_ids[0].expand(self.num_envs)
        self.timing.reset(mask)
        if self.random_magnitudes:
            for eff in self._mix_effects:
                eff.draw(mask)
        ids = new_ids.clone() if mask is None else torch.where(mask, new_ids, self.ids)
        self._set_ids(ids, mask)
        k = tensordict_reset.get(("plant", "k"))
        if self.actuator:
            if self._watchers:
                y = tensordict_reset.get("y_meas")
                rows = torch.ones_like(self.attacked) if mask is None else mask
                out, window = y, self.timing.window(k)
                for eff in self._watchers:
                    out = eff.sense(out, value=y, k=k, window=window, reset=rows)
                tensordict_reset.set("y_meas", out)
            self._flags(tensordict_reset, k)
            return tensordict_reset
        y, active = self.corrupt(k, tensordict_reset.get("y_meas"), mask)
        tensordict_reset.set("y_meas", y)
        self._flags(tensordict_reset, k, active)
        return tensordict_reset
