"""Cyber-attacks of SPEC §3 as a TorchRL transform, on the sensor or the actuator path."""

from __future__ import annotations

from types import SimpleNamespace

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Categorical, Composite
from torchrl.envs import Transform

from cps_bench.config import ATTACKS, AttackConfig
from cps_bench.envs.draws import Draws

ATTACK_IDS = {name: i for i, name in enumerate(ATTACKS)}


class Attack(Transform):
    """Corrupts the measurement (or the input) inside the window ``[k_a, k_b)``.

    Each episode carries one attack type: fixed (``types`` of length one) or drawn
    uniformly from ``types`` at every reset (the training mix). While active:

    * ``drift``: adds ``ρ (k - k_a) Ts``;
    * ``noise``: adds ``N(0, (m σ_n)²)``;
    * ``dos``: holds the value transmitted at ``k_a``;
    * ``fdi``: adds ``b_fdi``;
    * ``none``: nothing.

    With ``target="sensor"`` it rewrites ``"y_meas"`` after the channel; with
    ``target="actuator"`` it rewrites the plant input (``"action"`` on the inverse
    path). Either way it writes the ground truth ``("attack", "active")`` and
    ``("attack", "id")`` for the step of the observation.

    Args:
        cfg: attack parameters (window, magnitudes, target).
        types: attack types to use; one is drawn per episode.
        n_steps: episode length N.
        Ts: sampling time.
        noise_std: σ_n of the channel (the noise attack scales it by ``cfg.gain``).
        num_envs: batch size.
        draws: source of randomness.
    """

    def __init__(
        self,
        cfg: AttackConfig,
        *,
        types: list[str] | tuple[str, ...],
        n_steps: int,
        Ts: float,
        noise_std: float,
        num_envs: int,
        draws: Draws,
    ):
        actuator = cfg.target == "actuator"
        super().__init__(
            in_keys=["y_meas"],
            out_keys=["y_meas"],
            in_keys_inv=["action"] if actuator else [],
            out_keys_inv=["action"] if actuator else [],
        )
        unknown = [t for t in types if t not in ATTACK_IDS]
        if unknown or not types:
            raise ValueError(f"attack types {list(types)} must be a non-empty subset of {ATTACKS}")
        self.cfg = cfg
        self.actuator = actuator
        self.draws = draws
        self.num_envs = B = int(num_envs)
        self.k_a = round(cfg.start * n_steps)
        self.k_b = round(cfg.end * n_steps)
        self.Ts = Ts
        self.noise_scale = cfg.gain * noise_std
        self.types = tuple(types)
        self._type_ids = torch.tensor([ATTACK_IDS[t] for t in self.types])
        self._has_noise = "noise" in self.types
        self.st = SimpleNamespace(hold=torch.zeros(B, dtype=draws.dtype))
        self._set_ids(torch.full((B,), int(self._type_ids[0]), dtype=torch.int64))

    def _set_ids(self, ids: torch.Tensor) -> None:
        """Per-episode attack ids and the 0/1 coefficients of each effect."""
        st, dt = self.st, self.draws.dtype
        st.id = ids
        st.attacked = ids != ATTACK_IDS["none"]
        st.dos = ids == ATTACK_IDS["dos"]
        st.c_drift = (ids == ATTACK_IDS["drift"]).to(dt) * (self.cfg.rate * self.Ts)
        st.c_noise = (ids == ATTACK_IDS["noise"]).to(dt) * self.noise_scale
        st.c_fdi = (ids == ATTACK_IDS["fdi"]).to(dt) * self.cfg.bias

    @property
    def attack_id(self) -> torch.Tensor:
        return self.st.id

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        B = observation_spec.shape
        observation_spec["attack"] = Composite(
            active=Categorical(2, B, dtype=torch.bool),
            id=Bounded(0, len(ATTACKS) - 1, B, dtype=torch.int64),
            shape=B,
        )
        return observation_spec

    def corrupt(self, k: torch.Tensor, value: torch.Tensor, mask: torch.Tensor | None = None):
        """The attacked version of ``value`` at step ``k``, and the active flag."""
        st = self.st
        window = (k >= self.k_a) & (k < self.k_b)
        at_start = k == self.k_a
        if mask is not None:
            at_start = at_start & mask
        st.hold = torch.where(at_start, value, st.hold)
        # one type per episode: at most one coefficient is non-zero
        shift = st.c_drift * (k - self.k_a).to(value.dtype) + st.c_fdi
        if self._has_noise:
            shift = shift + st.c_noise * self.draws.normal("attack.noise", (self.num_envs,))
        out = torch.where(window, value + shift, value)
        out = torch.where(window & st.dos, st.hold, out)
        return out, window & st.attacked

    def _flags(self, td: TensorDictBase, k: torch.Tensor, active: torch.Tensor | None = None):
        if active is None:
            active = (k >= self.k_a) & (k < self.k_b) & self.st.attacked
        td.set(("attack", "active"), active)
        td.set(("attack", "id"), self.st.id)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        k = next_tensordict.get(("plant", "k"))
        if self.actuator:
            self._flags(next_tensordict, k)
            return next_tensordict
        y, active = self.corrupt(k, next_tensordict.get("y_meas"))
        next_tensordict.set("y_meas", y)
        self._flags(next_tensordict, k, active)
        return next_tensordict

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not self.actuator:
            return tensordict
        k = tensordict.get(("plant", "k"))
        u = tensordict.get("action")
        u_att, _ = self.corrupt(k, u.reshape(self.num_envs))
        tensordict.set("action", u_att.reshape(u.shape))
        return tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        mask = tensordict.get("_reset", None) if tensordict is not None else None
        mask = None if mask is None else mask.reshape(self.num_envs)
        if len(self.types) > 1:
            pick = self.draws.integers("attack.type", len(self.types), (self.num_envs,))
            new_ids = self._type_ids[pick]
        else:
            new_ids = self._type_ids[0].expand(self.num_envs)
        self._set_ids(new_ids.clone() if mask is None else torch.where(mask, new_ids, self.st.id))
        k = tensordict_reset.get(("plant", "k"))
        if self.actuator:
            self._flags(tensordict_reset, k)
            return tensordict_reset
        y, active = self.corrupt(k, tensordict_reset.get("y_meas"), mask)
        tensordict_reset.set("y_meas", y)
        self._flags(tensordict_reset, k, active)
        return tensordict_reset
