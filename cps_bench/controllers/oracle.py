"""``controller=mpc controller.oracle=true``: the MPC that knows what no controller can.

The oracle is the fixed MPC (same horizons, bounds and QP) with the cost weights of
``controller.oracle_weights`` (``bound``, the default: ``w_y = w_max[0]``, ``w_Δu = w_min[1]``,
the smallest ratio ``ρ = w_Δu / w_y`` any RL-MPC can set, which with a perfect model comes
closest to the minimum-MSE controller; ``fixed``: ``w_init``, the fixed MPC's cost, so that
the gap measures information alone), given

* the **true output** ``y_k`` (``("plant", "y")``) instead of the measurement: no channel
  noise, loss, delay or drift and no sensor attack reaches it (an ideal channel);
* the **true plant model** of the step instead of the nominal one, and the true state: the
  plant's ``true_model()`` and ``true_state()`` (docs/plants.md), held over the horizon.
  For ``plant=lpv`` ``a_k = 1 - Ts/τ_k``, ``b_k = Ts K/τ_k`` with the τ that acts on the next
  input (exact for ``plant.tau_schedule=episode``; for ``sinusoid`` the frozen-parameter
  model of the step); for a nonlinear plant the linearisation at the current state;
* an **unattacked input**: an actuator attack does not alter the input it commands
  (:attr:`cps_bench.envs.attacks.Attack.protect_actuator`; the attack still draws its
  random numbers and flags its window, so every other draw of the episode is the same).

Everything else is shared with the other controllers: the plants, references, channel
draws and attack windows of the evaluation seeds, and so the KPI windows. Its KPIs per
scenario are the reference of the optimality gap in the report (docs/observations.md).

The wrapper is :class:`cps_bench.controllers.mpc.OracleMPCWrapper`; a plant whose class
does not implement ``true_model`` refuses the oracle (``controller.oracle`` check).
"""

from __future__ import annotations

ORACLE_CONTROLLERS = ("mpc",)


def has_true_model(plant_cfg) -> bool:
    """Whether the plant of ``plant_cfg`` provides :meth:`Plant.true_model` (the oracle's)."""
    from cps_bench.envs.plants import Plant, plant_class

    return plant_class(plant_cfg).true_model is not Plant.true_model
