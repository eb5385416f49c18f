"""Cyber-attacks as a TorchRL transform, on the sensor or the actuator path.

Each episode has its own attack window (:class:`~cps_bench.envs.timing.AttackTiming`) and,
with ``attack.magnitudes=random`` (training), its own magnitudes drawn at every reset.
"""

from __future__ import annotations

from types import SimpleNamespace

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Categorical, Composite
from torchrl.envs import Transform

from cps_bench.config import ATTACKS, AttackConfig
from cps_bench.envs.draws import Draws
from cps_bench.envs.timing import AttackTiming

ATTACK_IDS = {name: i for i, name in enumerate(ATTACKS)}


class Attack(Transform):
    """Corrupts the measurement (or the input) inside the window ``[k_a, k_b)``.

    Each episode carries one attack type: fixed (``types`` of length one) or drawn
    uniformly from ``types`` at every reset (the training mix), and its own window
    ``[k_a, k_b)`` (``attack.timing``). While active:

    * ``drift``: adds ``ρ (k - k_a) Ts``;
    * ``noise``: adds ``N(0, (m σ_n)²)``;
    * ``dos``: holds the value transmitted at ``k_a``;
    * ``fdi``: adds ``b_fdi``;
    * ``replay``: plays back the values transmitted in ``[k_a - L, k_a)``, ``L = k_b - k_a``
      (the value at ``k`` is the one transmitted at ``k - L``; at step 0 if ``k - L < 0``,
      which the config rules out for runs that use replay);
    * ``none``: nothing.

    With ``cfg.magnitudes == "random"`` every reset draws, for the whole batch and in this
    order, ``ρ ~ U(rate_range)``, ``m ~ U(gain_range)``, ``|b| ~ U(bias_range)`` and the
    sign of ``b`` (±1 with probability 1/2); ``"nominal"`` draws nothing.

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
        self.timing = AttackTiming(cfg, n_steps=n_steps, num_envs=B, draws=draws)
        self.Ts = Ts
        self.noise_std = noise_std
        self.types = tuple(types)
        self._type_ids = torch.tensor([ATTACK_IDS[t] for t in self.types])
        self._has_noise = "noise" in self.types
        self.random_magnitudes = cfg.magnitudes == "random"
        dt = draws.dtype
        self.st = SimpleNamespace(
            hold=torch.zeros(B, dtype=dt),
            tape=torch.zeros(B, n_steps + 1, dtype=dt),  # replay: every transmitted value
            # magnitudes in float64: the nominal coefficients equal the scalar products
            rate=torch.full((B,), float(cfg.rate), dtype=torch.float64),
            gain=torch.full((B,), float(cfg.gain), dtype=torch.float64),
            bias=torch.full((B,), float(cfg.bias), dtype=torch.float64),
        )
        self._set_ids(torch.full((B,), int(self._type_ids[0]), dtype=torch.int64))

    @property
    def k_a(self) -> torch.Tensor:
        """First attacked step of each episode ([B])."""
        return self.timing.k_a

    @property
    def k_b(self) -> torch.Tensor:
        """First step after the attack of each episode ([B])."""
        return self.timing.k_b

    def _draw_magnitudes(self, mask: torch.Tensor | None) -> None:
        st, B, c = self.st, self.num_envs, self.cfg

        def u(name: str, lo_hi) -> torch.Tensor:
            x = self.draws.uniform(name, (B,)).double()
            return lo_hi[0] + (lo_hi[1] - lo_hi[0]) * x

        rate, gain = u("attack.rate", c.rate_range), u("attack.gain", c.gain_range)
        bias = u("attack.bias", c.bias_range)
        bias = torch.where(self.draws.uniform("attack.sign", (B,)) < 0.5, -bias, bias)
        for name, new in (("rate", rate), ("gain", gain), ("bias", bias)):
            setattr(st, name, new if mask is None else torch.where(mask, new, getattr(st, name)))

    def _set_ids(self, ids: torch.Tensor) -> None:
        """Per-episode attack ids and the coefficients of each effect."""
        st, dt = self.st, self.draws.dtype
        st.id = ids
        st.attacked = ids != ATTACK_IDS["none"]
        st.dos = ids == ATTACK_IDS["dos"]
        st.replay = ids == ATTACK_IDS["replay"]
        st.c_drift = ((ids == ATTACK_IDS["drift"]) * (st.rate * self.Ts)).to(dt)
        st.c_noise = ((ids == ATTACK_IDS["noise"]) * (st.gain * self.noise_std)).to(dt)
        st.c_fdi = ((ids == ATTACK_IDS["fdi"]) * st.bias).to(dt)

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
        st, k_a = self.st, self.timing.k_a
        window = self.timing.window(k)
        at_start = k == k_a
        if mask is not None:
            at_start = at_start & mask
        st.hold = torch.where(at_start, value, st.hold)
        # replay: record every transmitted value at its step, play back the one L steps ago
        n = st.tape.shape[1]
        step = k.reshape(-1, 1).clamp(0, n - 1)
        st.tape = st.tape.scatter(1, step, value.reshape(-1, 1).to(st.tape.dtype))
        src = (k - (self.timing.k_b - k_a)).reshape(-1, 1).clamp(0, n - 1)
        played = st.tape.gather(1, src).reshape(value.shape).to(value.dtype)
        # one type per episode: at most one coefficient is non-zero
        shift = st.c_drift * (k - k_a).to(value.dtype) + st.c_fdi
        if self._has_noise:
            shift = shift + st.c_noise * self.draws.normal("attack.noise", (self.num_envs,))
        out = torch.where(window, value + shift, value)
        out = torch.where(window & st.dos, st.hold, out)
        out = torch.where(window & st.replay, played, out)
        return out, window & st.attacked

    def _flags(self, td: TensorDictBase, k: torch.Tensor, active: torch.Tensor | None = None):
        if active is None:
            active = self.timing.window(k) & self.st.attacked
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
        self.timing.reset(mask)
        if self.random_magnitudes:
            self._draw_magnitudes(mask)
        self._set_ids(new_ids.clone() if mask is None else torch.where(mask, new_ids, self.st.id))
        k = tensordict_reset.get(("plant", "k"))
        if self.actuator:
            self._flags(tensordict_reset, k)
            return tensordict_reset
        y, active = self.corrupt(k, tensordict_reset.get("y_meas"), mask)
        tensordict_reset.set("y_meas", y)
        self._flags(tensordict_reset, k, active)
        return tensordict_reset
