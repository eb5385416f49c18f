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

The wrapper is :class:`cps_bench.controllers.mpc.OracleMPCWrapper`. A plant provides its
true model through :data:`TRUE_MODELS` (``name -> f(td, plant_cfg)``
returning the per-episode ``(A [B, n, n], B [B, n], C [B, n], x [B, n])`` as float64
numpy arrays, ``x`` the true state); a plant without an entry refuses the oracle.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from tensordict import TensorDictBase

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
