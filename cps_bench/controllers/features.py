"""Observation features of ``controller.obs=extended``: what a controller needs to notice an attack.

Per step ``k`` (from the measurement and the command the wrapper applied at ``k-1``):

* the innovation on the nominal model, ``ν_k = y_meas,k - (a y_meas,k-1 + b u_{k-1})``
  with ``a = 1 - Ts/τ̄``, ``b = Ts K/τ̄`` (0 at the first step of an episode);
* running means of ``|ν|`` and ``ν²``: ``m_k = (1 - β) m_{k-1} + β x_k``, ``β`` = ``ema``;
* ``h_k``, the number of steps since ``y_meas`` last changed (a held measurement: DoS,
  dropped packets).

The wrapper adds its integral state and the parameters in log scale
(:meth:`cps_bench.controllers.base.ControllerWrapper.param_features`).
"""

from __future__ import annotations

import torch
from torch import nn

from cps_bench.envs.state import FreshOnLoad, register_state

N_FEATURES = 4  # nu, mean |nu|, mean nu^2, steps since y_meas changed


class InnovationFeatures(FreshOnLoad, nn.Module):
    """State and update of the extended features over a batch of ``num_envs`` episodes.

    Args:
        a, b: the nominal model ``y_{k+1} = a y_k + b u_k``.
        num_envs: batch size.
        ema: ``β`` of the running means.
        dtype: floating dtype.
    """

    def __init__(self, a: float, b: float, *, num_envs: int, ema: float = 0.1, dtype=None):
        super().__init__()
        self.a, self.b, self.ema = float(a), float(b), float(ema)
        self.st = register_state(
            self,
            y_prev=torch.zeros(num_envs, dtype=dtype),
            last=torch.zeros(N_FEATURES, num_envs, dtype=dtype),
        )

    def step(self, y_meas: torch.Tensor, u_prev: torch.Tensor) -> torch.Tensor:
        """Features after a step, ``[4, B]``: ``(ν, mean |ν|, mean ν², h)``."""
        st = self.st
        nu = y_meas - (self.a * st.y_prev + self.b * u_prev)
        _, m_abs, m_sq, held = st.last
        beta = self.ema
        m_abs = (1.0 - beta) * m_abs + beta * nu.abs()
        m_sq = (1.0 - beta) * m_sq + beta * nu * nu
        held = torch.where(y_meas == st.y_prev, held + 1.0, 0.0)
        st.y_prev = y_meas
        st.last = torch.stack((nu, m_abs, m_sq, held))
        return st.last

    def reset(self, mask: torch.Tensor, y_meas: torch.Tensor) -> torch.Tensor:
        """Features at a reset: 0 for the masked episodes, unchanged for the others."""
        st = self.st
        st.y_prev = torch.where(mask, y_meas, st.y_prev)
        st.last = torch.where(mask, 0.0, st.last)
        return st.last
