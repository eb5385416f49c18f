"""The lossy network channel of SPEC §2 as a TorchRL transform on the measurement path."""

from __future__ import annotations

from types import SimpleNamespace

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

    NEVER = 2**62  # arrival step of a lost packet

    def __init__(self, cfg: ChannelConfig, *, n_steps: int, num_envs: int, draws: Draws):
        super().__init__(in_keys=[("plant", "y")], out_keys=["y_meas"])
        self.cfg = cfg
        self.draws = draws
        self.num_envs = B = int(num_envs)
        self.k_drift = round(cfg.drift_start * n_steps)
        self.slots = S = int(cfg.max_delay) + 1
        dt = draws.dtype
        # The FIFO is slot-major ([S, B]): packet k lives in slot k % S, which holds the
        # only packets (k - S, k] that can still arrive. Transient state, not a buffer.
        self.st = SimpleNamespace(
            ring_val=torch.zeros(S, B, dtype=dt),
            ring_idx=torch.full((S, B), -1, dtype=torch.int64),  # send index of the packet
            ring_arr=torch.full((S, B), self.NEVER, dtype=torch.int64),  # arrival step
            last_val=torch.zeros(B, dtype=dt),
            last_idx=torch.full((B,), -1, dtype=torch.int64),
        )

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec["y_meas"] = Unbounded(observation_spec.shape, dtype=self.draws.dtype)
        return observation_spec

    def measure(self, k: torch.Tensor, y: torch.Tensor, mask: torch.Tensor | None = None):
        """Send ``y`` (true output at step ``k``) and return what the receiver holds.

        ``mask`` limits the state update to some episodes (partial resets).
        """
        cfg, st = self.cfg, self.st
        if not cfg.enabled:
            return y
        B = self.num_envs
        noise = self.draws.normal("channel.noise", (B,))
        drop_u = self.draws.uniform("channel.drop", (B,))
        delay = self.draws.integers("channel.delay", self.slots, (B,))
        sent = y + cfg.noise_std * noise
        arrival = torch.where(drop_u >= cfg.p_drop, k + delay, self.NEVER)
        slot = (k % self.slots).unsqueeze(0)
        if mask is None:
            st.ring_val.scatter_(0, slot, sent.unsqueeze(0))
            st.ring_idx.scatter_(0, slot, k.unsqueeze(0))
            st.ring_arr.scatter_(0, slot, arrival.unsqueeze(0))
        else:  # partial reset: only the masked episodes send
            hit = (torch.arange(self.slots).unsqueeze(-1) == slot) & mask
            st.ring_val = torch.where(hit, sent, st.ring_val)
            st.ring_idx = torch.where(hit, k, st.ring_idx)
            st.ring_arr = torch.where(hit, arrival, st.ring_arr)
        # the newest packet that has arrived; used only if newer than the one in use
        arrived = (st.ring_arr <= k) & (st.ring_idx > st.last_idx)
        best = torch.where(arrived, st.ring_idx, -1).amax(0)
        fresh = best > st.last_idx
        if mask is not None:
            fresh = fresh & mask
        value = st.ring_val.gather(0, (best.clamp(min=0) % self.slots).unsqueeze(0))[0]
        st.last_val = torch.where(fresh, value, st.last_val)
        st.last_idx = torch.where(fresh, best, st.last_idx)
        bias = cfg.drift_rate * (k - self.k_drift).clamp(min=0).to(y.dtype)
        return st.last_val + bias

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
        st = self.st
        m = torch.ones(self.num_envs, dtype=torch.bool) if mask is None else mask
        st.ring_idx = torch.where(m, -1, st.ring_idx)
        st.ring_arr = torch.where(m, self.NEVER, st.ring_arr)
        st.last_val = torch.where(m, y, st.last_val)
        st.last_idx = torch.where(m, -1, st.last_idx)
        tensordict_reset.set("y_meas", self.measure(k, y, mask))
        return tensordict_reset
