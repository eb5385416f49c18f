"""Observation features of ``controller.obs=extended``: what a controller needs to notice an attack.

Per step ``k`` (from the measurement and the command the wrapper applied at ``k-1``):

* the innovation on the nominal model, ``ν_k = y_meas,k - (a y_meas,k-1 + b u_{k-1} + d)``
  with ``a = 1 - Ts/τ̄``, ``b = Ts K/τ̄`` on ``plant=lpv`` (0 at the first step of an
  episode; ``d = (1 - a) x_op - b u_op`` for a model linearised at an operating point,
  0 for a linear plant); for a plant whose state is not its output the innovation of the
  Kalman filter on the nominal model (:mod:`cps_bench.controllers.estimator`);
* running means of ``|ν|`` and ``ν²``: ``m_k = (1 - β) m_{k-1} + β x_k``, ``β`` = ``ema``;
* ``h_k``, the number of steps since ``y_meas`` last changed (a held measurement: DoS,
  dropped packets).

The wrapper adds its integral state and the parameters in log scale
(:meth:`cps_bench.controllers.base.ControllerWrapper.param_features`).
"""

from __future__ import annotations

import torch
from torch import nn

from cps_bench.controllers.estimator import KalmanFilter
from cps_bench.envs.plants import LinearModel
from cps_bench.envs.state import FreshOnLoad, register_state

N_FEATURES = 4  # nu, mean |nu|, mean nu^2, steps since y_meas changed


class InnovationFeatures(FreshOnLoad, nn.Module):
    """State and update of the extended features over a batch of ``num_envs`` episodes.

    Args:
        a, b: the nominal model ``y_{k+1} = a y_k + b u_k (+ d)``.
        num_envs: batch size.
        ema: ``β`` of the running means.
        dtype: floating dtype.
        d: the model's constant term (an operating point's offset).
    """

    def __init__(
        self, a: float, b: float, *, num_envs: int, ema: float = 0.1, dtype=None, d: float = 0.0
    ):
        super().__init__()
        self.a, self.b, self.ema, self.d = float(a), float(b), float(ema), float(d)
        self.st = register_state(
            self,
            y_prev=torch.zeros(num_envs, dtype=dtype),
            last=torch.zeros(N_FEATURES, num_envs, dtype=dtype),
        )

    def step(self, y_meas: torch.Tensor, u_prev: torch.Tensor) -> torch.Tensor:
        """Features after a step, ``[4, B]``: ``(ν, mean |ν|, mean ν², h)``."""
        st = self.st
        nu = self.innovation(y_meas, u_prev)
        _, m_abs, m_sq, held = st.last
        beta = self.ema
        m_abs = (1.0 - beta) * m_abs + beta * nu.abs()
        m_sq = (1.0 - beta) * m_sq + beta * nu * nu
        held = torch.where(y_meas == st.y_prev, held + 1.0, 0.0)
        st.y_prev = y_meas
        st.last = torch.stack((nu, m_abs, m_sq, held))
        return st.last

    def innovation(self, y_meas: torch.Tensor, u_prev: torch.Tensor) -> torch.Tensor:
        pred = self.a * self.st.y_prev + self.b * u_prev
        return y_meas - (pred + self.d if self.d else pred)

    def reset(self, mask: torch.Tensor, y_meas: torch.Tensor) -> torch.Tensor:
        """Features at a reset: 0 for the masked episodes, unchanged for the others."""
        st = self.st
        st.y_prev = torch.where(mask, y_meas, st.y_prev)
        st.last = torch.where(mask, 0.0, st.last)
        return st.last


class KalmanFeatures(InnovationFeatures):
    """:class:`InnovationFeatures` whose ``ν`` is the Kalman filter's innovation (``n > 1`` states).

    Args:
        model: the nominal model.
        num_envs: batch size.
        ema: ``β`` of the running means.
        dtype: floating dtype.
        q, r: the filter's design variances.
    """

    def __init__(
        self,
        model: LinearModel,
        *,
        num_envs: int,
        ema: float = 0.1,
        dtype=None,
        q: float = 1e-4,
        r: float = 1e-4,
    ):
        super().__init__(0.0, 0.0, num_envs=num_envs, ema=ema, dtype=dtype)
        self.kf = KalmanFilter(model, q=q, r=r, num_envs=num_envs, dtype=dtype)

    def innovation(self, y_meas: torch.Tensor, u_prev: torch.Tensor) -> torch.Tensor:
        return self.kf.update(y_meas, u_prev)

    def reset(self, mask: torch.Tensor, y_meas: torch.Tensor) -> torch.Tensor:
        self.kf.reset(mask, y_meas)
        return super().reset(mask, y_meas)


def make_features(model: LinearModel, *, num_envs: int, dtype=None) -> InnovationFeatures:
    """The extended features for the plant's nominal ``model``.

    One state measured directly (``plant=lpv``, ``plant=tank``): the one-step innovation
    from the previous measurement; more states: the Kalman filter's innovation.
    """
    if model.state_is_output:
        a, b = float(model.A[0, 0]), float(model.B[0, 0])
        d = (1.0 - a) * float(model.x_op[0]) - b * model.u_op
        return InnovationFeatures(a, b, num_envs=num_envs, dtype=dtype, d=d)
    return KalmanFeatures(model, num_envs=num_envs, dtype=dtype)
