"""``controller=mpc controller.oracle=true``: the MPC that knows what no controller can.

The oracle is the fixed MPC (same horizons, bounds and QP) with the cost weights of
``controller.oracle_weights`` (``bound``, the default: ``w_y = w_max[0]``, ``w_Δu = w_min[1]``,
the smallest ratio ``ρ = w_Δu / w_y`` any RL-MPC can set, which with a perfect model comes
closest to the minimum-MSE controller; ``fixed``: ``w_init``, the fixed MPC's cost, so that
the gap measures information alone), given

* the **true output** ``y_k`` (``("plant", "y")``) instead of the measurement: no channel
  noise, loss, delay or drift and no sensor attack reaches it (an ideal channel);
* the **true plant model** of the step instead of the nominal one: for the LPV plant
  ``a_k = 1 - Ts/τ_k``, ``b_k = Ts K/τ_k`` with the τ that acts on the next input
  (``("plant", "tau")``), held over the horizon (exact for ``plant.tau_schedule=episode``;
  for ``sinusoid`` the frozen-parameter model of the step);
* an **unattacked input**: an actuator attack does not alter the input it commands
  (:attr:`cps_bench.envs.attacks.Attack.protect_actuator`; the attack still draws its
  random numbers and flags its window, so every other draw of the episode is the same).

Everything else is shared with the other controllers: the plants, references, channel
draws and attack windows of the evaluation seeds, and so the KPI windows. Its KPIs per
scenario are the reference of the optimality gap in the report (docs/observations.md).

A plant provides its true model through :data:`TRUE_MODELS` (``name -> f(td, plant_cfg)``
returning the per-episode ``(A [B, n, n], B [B, n], C [B, n], x [B, n])`` as float64
numpy arrays, ``x`` the true state); a plant without an entry refuses the oracle.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np
import torch
from tensordict import TensorDictBase

from cps_bench.controllers.mpc import MPCWrapper
from cps_bench.controllers.mpc_qp import MPCQP

ORACLE_CONTROLLERS = ("mpc",)

TrueModel = Callable[
    [TensorDictBase, object], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
]


def lpv_true_model(td: TensorDictBase, plant) -> tuple[np.ndarray, ...]:
    """The LPV plant's model of the step: ``a = 1 - Ts/τ_k``, ``b = Ts K/τ_k``, ``x = y_k``."""
    tau = td.get(("plant", "tau")).double().numpy()
    y = td.get(("plant", "y")).double().numpy()
    B = tau.shape[0]
    a = (1.0 - plant.Ts / tau).reshape(B, 1, 1)
    b = (plant.Ts * plant.K / tau).reshape(B, 1)
    return a, b, np.ones((B, 1)), y.reshape(B, 1)


#: plant name -> its true model (the LPV plant's config has no ``name``: ``lpv``)
TRUE_MODELS: dict[str, TrueModel] = {"lpv": lpv_true_model}


def plant_name(plant_cfg) -> str:
    return str(getattr(plant_cfg, "name", "lpv"))


def has_true_model(plant_cfg) -> bool:
    return plant_name(plant_cfg) in TRUE_MODELS


class OracleMPCWrapper(MPCWrapper):
    """The MPC on the true state with the true model of each episode (see the module).

    One :class:`MPCQP` per distinct model, cached (the models of a batch of
    ``tau_schedule=episode`` episodes are fixed for the episode); each episode's QP is
    solved by the exact single-instance path. A failed solve holds ``u_{k-1}``, as the MPC's.
    """

    MAX_CACHE = 4096

    def __init__(self, cfg, *, plant_cfg, **kwargs):
        if cfg.oracle_weights == "bound":
            cfg = replace(cfg, w_init=[cfg.w_max[0], cfg.w_min[1]])
        super().__init__(cfg, **kwargs)
        self.plant_cfg = plant_cfg
        self.true_model = TRUE_MODELS[plant_name(plant_cfg)]
        self._qps: dict[bytes, MPCQP] = {}
        self._model: tuple[np.ndarray, ...] | None = None

    def measurement(self, td: TensorDictBase) -> torch.Tensor:
        """The true output (and, kept for :meth:`control`, the true model of the step)."""
        self._model = self.true_model(td, self.plant_cfg)
        return td.get(("plant", "y"))

    def _qp(self, A: np.ndarray, Bm: np.ndarray, C: np.ndarray) -> MPCQP:
        key = np.concatenate([A.ravel(), Bm.ravel(), C.ravel()]).tobytes()
        qp = self._qps.get(key)
        if qp is None:
            if len(self._qps) >= self.MAX_CACHE:
                self._qps.clear()
            cfg = self.cfg
            qp = MPCQP(A, Bm, C, ny=cfg.ny, nu=cfg.nu, u_min=self.u_min, u_max=self.u_max)
            self._qps[key] = qp
        return qp

    def control(self, e, y_meas, r, action):
        st = self.st
        if action is not None:
            st.params = self.action_map.apply(st.params, action)
        st.integ = (st.integ + e * self.Ts).clamp(-self.cfg.i_max, self.cfg.i_max)
        A, Bm, C, x = self._model
        rs, us = r.double().numpy(), st.u.double().numpy()
        w = st.params.double().numpy()
        u = np.empty(self.num_envs)
        ok = np.empty(self.num_envs, dtype=bool)
        for i in range(self.num_envs):
            seq, ok[i] = self._qp(A[i], Bm[i], C[i]).solve_fast(
                x[i], float(rs[i]), float(us[i]), float(w[i, 0]), float(w[i, 1])
            )
            u[i] = seq[0] if ok[i] else us[i]
        self.fallbacks += int((~ok).sum())
        return torch.from_numpy(u).to(self.dtype)
