"""The lossy network channel (docs/model.md, Channel) as a TorchRL transform on the measurement path."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import Transform

from cps_bench.config.schema import ChannelConfig
from cps_bench.envs.draws import Draws
from cps_bench.envs.state import FreshOnLoad, partial_reset, register_state
from cps_bench.envs.step import Component


class CPSChannel(Component, FreshOnLoad, Transform):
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

    has_inverse = False  # the measurement path only

    def __init__(self, cfg: ChannelConfig, *, n_steps: int, num_envs: int, draws: Draws):
        super().__init__(in_keys=[("plant", "y")], out_keys=["y_meas"])
        self.cfg = cfg
        self.draws = draws
        self.num_envs = B = int(num_envs)
        self.k_drift = round(cfg.drift_start * n_steps)
        self.slots = S = int(cfg.max_delay) + 1
        dt = draws.dtype
        # Arrival slots ([S + 1, B]): row (k + d) % S holds the newest packet that arrives at
        # step k + d. A packet sent at k is newer than any pending one, so it always takes its
        # row; lost packets go to the extra row S, which is never read. Buffers (state_dict).
        self.st = register_state(
            self,
            pend_val=torch.zeros(S + 1, B, dtype=dt),
            pend_idx=torch.full((S + 1, B), -1, dtype=torch.int64),  # send index, -1: none
            last_val=torch.zeros(B, dtype=dt),
            last_idx=torch.full((B,), -1, dtype=torch.int64),
            now=torch.zeros(B, dtype=torch.int64),  # k % S, kept incrementally (int % is slow)
        )
        # drift bias per step index k = 0..N (one table lookup instead of four ops)
        k_all = torch.arange(n_steps + 1)
        self.bias_table = cfg.drift_rate * (k_all - self.k_drift).clamp(min=0).to(dt)
        # i % S for i in 0..2S-1: the arrival row (now + d) % S and the next slot (now + 1) % S
        # as one lookup each (int % and compare-and-select cost more tensor ops)
        self.wrap = torch.arange(2 * S) % S
        self.succ = self.wrap[1 : S + 1].clone()

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec["y_meas"] = Unbounded(observation_spec.shape, dtype=self.draws.dtype)
        return observation_spec

    def measure(self, k: torch.Tensor, y: torch.Tensor, mask: torch.Tensor | None = None):
        """Send ``y`` (true output at step ``k``) and return what the receiver holds.

        The newest packet received by step ``k`` is the newer of the one in use and the
        newest arriving exactly at ``k`` (every earlier arrival was already considered).
        ``mask`` limits the state update to some episodes (partial resets).
        """
        cfg, st, S = self.cfg, self.st, self.slots
        if not cfg.enabled:
            return y
        B = self.num_envs
        noise = self.draws.normal("channel.noise", (B,))
        drop_u = self.draws.uniform("channel.drop", (B,))
        delay = self.draws.integers("channel.delay", S, (B,))
        if mask is not None:  # partial reset: the reset episodes restart their slot counter
            st.now = torch.where(mask, k % S, st.now)
        lost = drop_u < cfg.p_drop
        if mask is not None:
            lost = lost | ~mask
        at = self.wrap.index_select(0, st.now + delay)  # (k + d) % S
        row = at.masked_fill_(lost, S).unsqueeze(0)
        st.pend_val.scatter_(0, row, (y + cfg.noise_std * noise).unsqueeze(0))
        st.pend_idx.scatter_(0, row, k.unsqueeze(0))
        now = st.now.unsqueeze(0)
        cand_idx = st.pend_idx.gather(0, now)[0]
        cand_val = st.pend_val.gather(0, now)[0]
        if mask is None:  # the row is free for step k + S
            st.pend_idx.scatter_(0, now, -1)
        else:
            st.pend_idx.scatter_(0, now, torch.where(mask, -1, cand_idx).reshape(1, B))
        fresh = cand_idx > st.last_idx
        if mask is not None:
            fresh = fresh & mask
        st.last_val = torch.where(fresh, cand_val, st.last_val)
        st.last_idx = torch.where(fresh, cand_idx, st.last_idx)
        nxt = self.succ.index_select(0, st.now)  # (k + 1) % S
        st.now = nxt if mask is None else torch.where(mask, nxt, st.now)
        k = k.clamp(max=self.bias_table.numel() - 1)
        return st.last_val + self.bias_table.index_select(0, k)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        y = next_tensordict.get(("plant", "y"))
        k = next_tensordict.get(("plant", "k"))
        next_tensordict.set("y_meas", self.measure(k, y))
        return next_tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        mask = partial_reset(tensordict, self.num_envs)
        y = tensordict_reset.get(("plant", "y"))
        k = tensordict_reset.get(("plant", "k"))
        st = self.st
        m = torch.ones(self.num_envs, dtype=torch.bool) if mask is None else mask
        st.pend_idx = torch.where(m, -1, st.pend_idx)
        st.last_val = torch.where(m, y, st.last_val)
        st.last_idx = torch.where(m, -1, st.last_idx)
        tensordict_reset.set("y_meas", self.measure(k, y, mask))
        return tensordict_reset
