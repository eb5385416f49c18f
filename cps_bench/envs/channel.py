"""The lossy network channel of SPEC §2 as a TorchRL transform on the measurement path."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import Transform

from cps_bench.config import ChannelConfig
from cps_bench.envs.draws import Draws


class CPSChannel(Transform):
    """Noise → dropout → random delay (FIFO) → quasi-static drift, every step.

    Each packet ``ỹ_k = y_k + N(0, σ_n²)`` is lost with probability ``p_drop`` or
    arrives after ``d_k ∈ {0..max_delay}`` steps. At step ``k`` the receiver takes the
    newest packet that has arrived; if none is newer than the last one it used, it
    holds the last received value, so the measurement never goes back in time. After
    step ``k_drift = round(drift_start · N)`` a bias ``b_k = δ (k - k_drift)`` is added.
    Until the first packet arrives the receiver holds the initial true output.
    With ``enabled=False`` (``channel=ideal``) the measurement is the true output.

    Reads ``("plant", "y")`` and ``("plant", "k")``; writes ``"y_meas"``.

    Args:
        cfg: channel parameters.
        n_steps: episode length N.
        num_envs: batch size.
        draws: source of randomness (shared with the environment).
    """

    def __init__(self, cfg: ChannelConfig, *, n_steps: int, num_envs: int, draws: Draws):
        super().__init__(in_keys=[("plant", "y")], out_keys=["y_meas"])
        self.cfg = cfg
        self.draws = draws
        self.num_envs = B = int(num_envs)
        self.k_drift = round(cfg.drift_start * n_steps)
        self.slots = S = int(cfg.max_delay) + 1
        dt = draws.dtype
        self.ring_val = torch.zeros(B, S, dtype=dt)
        self.ring_idx = torch.full((B, S), -1, dtype=torch.int64)  # send index of the packet
        self.ring_arr = torch.zeros(B, S, dtype=torch.int64)  # arrival step
        self.ring_ok = torch.zeros(B, S, dtype=torch.bool)  # not dropped
        self.last_val = torch.zeros(B, dtype=dt)
        self.last_idx = torch.full((B,), -1, dtype=torch.int64)
        self._slot_ids = torch.arange(S)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec["y_meas"] = Unbounded(observation_spec.shape, dtype=self.draws.dtype)
        return observation_spec

    def measure(self, k: torch.Tensor, y: torch.Tensor, mask: torch.Tensor | None = None):
        """Send ``y`` (true output at step ``k``) and return what the receiver holds.

        ``mask`` limits the state update to some episodes (partial resets).
        """
        cfg = self.cfg
        if not cfg.enabled:
            return y
        B = self.num_envs
        noise = self.draws.normal("channel.noise", (B,))
        drop_u = self.draws.uniform("channel.drop", (B,))
        delay = self.draws.integers("channel.delay", self.slots, (B,))
        sent = y + cfg.noise_std * noise
        onehot = self._slot_ids == (k % self.slots).unsqueeze(-1)
        if mask is not None:
            onehot = onehot & mask.unsqueeze(-1)
        self.ring_val = torch.where(onehot, sent.unsqueeze(-1), self.ring_val)
        self.ring_idx = torch.where(onehot, k.unsqueeze(-1), self.ring_idx)
        self.ring_arr = torch.where(onehot, (k + delay).unsqueeze(-1), self.ring_arr)
        self.ring_ok = torch.where(onehot, (drop_u >= cfg.p_drop).unsqueeze(-1), self.ring_ok)
        # newest packet that has arrived and is newer than the one in use
        usable = self.ring_ok & (self.ring_arr <= k.unsqueeze(-1))
        usable = usable & (self.ring_idx > self.last_idx.unsqueeze(-1))
        best_idx, pos = torch.where(usable, self.ring_idx, -1).max(dim=-1)
        fresh = best_idx > self.last_idx
        if mask is not None:
            fresh = fresh & mask
        self.last_val = torch.where(fresh, self.ring_val.gather(-1, pos[:, None])[:, 0], self.last_val)
        self.last_idx = torch.where(fresh, best_idx, self.last_idx)
        bias = cfg.drift_rate * (k - self.k_drift).clamp(min=0).to(y.dtype)
        return self.last_val + bias

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        y = next_tensordict.get(("plant", "y"))
        k = next_tensordict.get(("plant", "k"))
        next_tensordict.set("y_meas", self.measure(k, y))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        mask = tensordict.get("_reset", None) if tensordict is not None else None
        mask = None if mask is None else mask.reshape(self.num_envs)
        y = tensordict_reset.get(("plant", "y"))
        k = tensordict_reset.get(("plant", "k"))
        m = torch.ones(self.num_envs, dtype=torch.bool) if mask is None else mask
        mc = m.unsqueeze(-1)
        self.ring_idx = torch.where(mc, -1, self.ring_idx)
        self.ring_ok = torch.where(mc, False, self.ring_ok)
        self.last_val = torch.where(m, y, self.last_val)
        self.last_idx = torch.where(m, -1, self.last_idx)
        tensordict_reset.set("y_meas", self.measure(k, y, mask))
        return tensordict_reset
