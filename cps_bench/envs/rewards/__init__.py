"""The reward transform: a registered shape ``r_perf``, effort regularisers, terminal reward.

Each reward shape is one module of this package that registers itself in
:data:`cps_bench.config.registry.REWARDS` with its schema (a :class:`RewardConfig` subclass with
the shape's own parameters) and ``r_perf`` as a function::

    r_perf(e, e_prev, integ, integ_prev, cfg) -> tensor

The model is in docs/model.md (Rewards).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs import Transform

from cps_bench.config.base import RewardConfig
from cps_bench.config.registry import REWARDS
from cps_bench.envs.state import FreshOnLoad, partial_reset, register_state
from cps_bench.envs.step import Component


def effort_cost(du: torch.Tensor, u: torch.Tensor, cfg: RewardConfig) -> torch.Tensor:
    """``β_Δu |Δu| + γ_u u²`` (``du_penalty=abs``) or ``β_Δu Δu² + γ_u u²`` (``square``)."""
    move = du * du if cfg.du_penalty == "square" else du.abs()
    return cfg.beta_du * move + cfg.gamma_u * u * u


def terminal_reward(e_T: torch.Tensor, cfg: RewardConfig) -> torch.Tensor:
    """``R_T = R_fail + (R_win - R_fail) P_obs`` with ``P_obs = max(0, 1 - min(1, |e_T|/e_max))``."""
    p_obs = (1.0 - (e_T.abs() / cfg.e_max).clamp(max=1.0)).clamp(min=0.0)
    return cfg.r_fail + (cfg.r_win - cfg.r_fail) * p_obs


class Reward(Component, FreshOnLoad, Transform):
    """``r_k = r_perf - effort - cost e_{k+1}²`` (+ ``R_T`` at the last step).

    ``effort`` is :func:`effort_cost` (``β_Δu |Δu|`` or ``β_Δu Δu²``, plus ``γ_u u_k²``);
    ``cost`` keeps the tracking cost explicit whatever the shape (0: the paper's rewards).

    The reward of the step that applies ``u_k`` is computed from the measured errors
    before (``e_k = r_k - y_meas_k``) and after it (``e_{k+1}``), so the action is
    credited with the error it produces. ``u_k`` is the controller's command
    (``("controller", "u")``, or the raw action without a wrapper). The integral
    ``I_k = clip(I_{k-1} + e_k Ts, ±i_max)`` of the measured error is kept here (``lya``
    uses it).

    Args:
        cfg: reward parameters (``cfg.name`` selects the registered shape).
        Ts: sampling time.
        num_envs: batch size.
        dtype: floating dtype.
    """

    has_inverse = False  # the measurement path only

    def __init__(self, cfg: RewardConfig, *, Ts: float, num_envs: int, dtype=torch.float32):
        super().__init__(in_keys=["y_meas"], out_keys=["reward"])
        REWARDS.check("reward.name", cfg.name)
        self.cfg = cfg
        self.perf = REWARDS[cfg.name].impl
        self.Ts = Ts
        self.num_envs = num_envs
        self.st = register_state(
            self,
            u_prev=torch.zeros(num_envs, dtype=dtype),
            integ=torch.zeros(num_envs, dtype=dtype),
        )

    @staticmethod
    def _error(td: TensorDictBase) -> torch.Tensor:
        return td.get(("ref", "r")) - td.get("y_meas")

    def reward(
        self, e_prev: torch.Tensor, e: torch.Tensor, u: torch.Tensor, last: torch.Tensor
    ) -> torch.Tensor:
        """``r_k`` ([B]) of the move from error ``e_prev`` to ``e`` under the command ``u``;
        ``last`` ([B] bool) marks the episodes at their last step. Updates the integral
        and ``u_prev``."""
        cfg, st = self.cfg, self.st
        integ = (st.integ + e * self.Ts).clamp(-cfg.i_max, cfg.i_max)
        r = self.perf(e, e_prev, integ, st.integ, cfg)
        r = r - effort_cost(u - st.u_prev, u, cfg)
        if cfg.cost:
            r = r - cfg.cost * e * e
        if bool(last.any()):
            r = torch.where(last, r + terminal_reward(e, cfg), r)
        st.integ = integ
        st.u_prev = u
        return r

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        e_prev = tensordict.get(("ref", "r")) - tensordict.get("y_meas")  # _error, inlined
        e = next_tensordict.get(("ref", "r")) - next_tensordict.get("y_meas")
        u = next_tensordict.get(("controller", "u"), None)  # _command, inlined
        if u is None:
            u = tensordict.get("action").reshape(self.num_envs)
        last = next_tensordict.get("truncated").reshape(self.num_envs)
        next_tensordict.set("reward", self.reward(e_prev, e, u, last).unsqueeze(-1))
        return next_tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        mask = partial_reset(tensordict, self.num_envs)
        e0 = self._error(tensordict_reset)
        i0 = (e0 * self.Ts).clamp(-self.cfg.i_max, self.cfg.i_max)
        st = self.st
        if mask is None:
            st.integ, st.u_prev = i0, torch.zeros_like(st.u_prev)
        else:
            st.integ = torch.where(mask, i0, st.integ)
            st.u_prev = torch.where(mask, 0.0, st.u_prev)
        return tensordict_reset
