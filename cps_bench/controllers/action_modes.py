"""How the agent's action sets a controller's parameters (``controller.action_mode``).

* ``increment`` (the paper): ``θ_k = clip(θ_{k-1} + a_k, θ_min, θ_max)``,
  ``a ∈ [-Δ, Δ]`` (``controller.action_scale``). The parameters integrate the action, so
  exploration noise accumulates into them over an episode.
* ``residual``: the action *sets* the driven parameters around the fixed start in log
  space, ``log θ_k = log θ_0 + c · a_k`` with ``a ∈ [-1, 1]`` (``c`` =
  ``controller.residual_scale``), then the clip to the bounds. The zero action is exactly
  the fixed controller and nothing integrates.
* ``log_increment``: mean-reverting increments of ``f = log(θ / θ_0)``,
  ``f_k = (1 - η) f_{k-1} + c · a_k`` (``η`` = ``controller.revert``), so the drift is
  bounded, ``|f| ≤ c / η``.

In the two log modes only the *driven* parameters move (RL-PID: the three gains; RL-MPC:
``w_Δu``, i.e. the ratio ``ρ = w_Δu / w_y`` that alone shapes the QP's solution); the others
stay at their start. A driven parameter that starts at 0 stays at 0.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from cps_bench.envs.state import FreshOnLoad, register_state


class ActionMap(FreshOnLoad, nn.Module):
    """The map ``(θ_{k-1}, a_k) -> θ_k`` of one ``action_mode`` over a batch.

    Args:
        mode: ``increment`` | ``residual`` | ``log_increment``.
        init, low, high: start and bounds of the parameters, ``[P]`` (``init`` may be one
            start per episode, ``[B, P]``).
        action_scale: ``Δ`` per parameter (``increment``), ``[P]``.
        driven: indices of the parameters the log modes set.
        residual_scale: ``c`` per driven parameter.
        revert: ``η`` of ``log_increment``.
        num_envs: batch size.

    Examples:
        >>> m = ActionMap("residual", torch.tensor([1.0, 0.1]), torch.tensor([0.1, 0.01]),
        ...               torch.tensor([100.0, 10.0]), action_scale=[1.0, 0.1], driven=[1],
        ...               residual_scale=[2.0], num_envs=1)
        >>> m.apply(m.init.expand(1, 2), torch.tensor([[0.5]]))
        tensor([[1.0000, 0.2718]])
    """

    def __init__(
        self,
        mode: str,
        init: torch.Tensor,
        low: torch.Tensor,
        high: torch.Tensor,
        *,
        action_scale: Sequence[float],
        driven: Sequence[int],
        residual_scale: Sequence[float],
        revert: float = 0.0,
        num_envs: int,
    ):
        if mode not in ("increment", "residual", "log_increment"):
            raise ValueError(
                f"controller.action_mode={mode!r} is not allowed: "
                "one of increment, residual, log_increment"
            )
        super().__init__()
        self.mode = mode
        self.init, self.low, self.high = init, low, high
        dtype = init.dtype
        self.driven = torch.tensor(list(driven), dtype=torch.int64)
        self.c = torch.tensor(list(residual_scale), dtype=dtype)
        self.revert = float(revert)
        if mode == "increment":
            self.high_action = torch.tensor(list(action_scale), dtype=dtype)
        else:
            self.high_action = torch.ones(len(self.driven), dtype=dtype)
        # per-episode state (a buffer): the log factor f of log_increment
        self.st = register_state(
            self, log_factor=torch.zeros(num_envs, len(self.driven), dtype=dtype)
        )

    @property
    def action_dim(self) -> int:
        return int(self.high_action.numel())

    def apply(self, params: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``θ_k`` ([B, P]) from ``θ_{k-1}`` ([B, P]) and ``a_k`` ([B, action_dim])."""
        if self.mode == "increment":
            return torch.clamp(params + action, self.low, self.high)
        if self.mode == "residual":
            f = self.c * action
        else:
            f = (1.0 - self.revert) * self.st.log_factor + self.c * action
            self.st.log_factor = f
        # out of place (a compiled step cannot write traced values into a constant's copy)
        driven = self.init[..., self.driven] * torch.exp(f)  # init: [P] or [B, P]
        out = self.init.expand_as(params).index_copy(1, self.driven, driven)
        return torch.clamp(out, self.low, self.high)

    def reset(self, mask: torch.Tensor) -> None:
        """Start the masked episodes' log factor from 0 (``log_increment``)."""
        self.st.log_factor = torch.where(mask.unsqueeze(-1), 0.0, self.st.log_factor)
