# @package _global_
# The fixed starts of experiment=learning alone (fixed PID, SIMC PID, fixed MPC, seeds 0-4).
#   python -m cps_bench.run -m experiment=learning_baselines hydra/launcher=joblib
defaults:
  - learning
  - _self_

hydra:
  sweeper:
    grids:
      - {controller: "${cps_bench.choices:controller,tunable}", algo: none, seed: "0,1,2,3,4"}
      - {controller: pid, controller.tuning: simc, algo: none, seed: "0,1,2,3,4"}
  sweep:
    dir: multirun/learning_baselines/${now:%Y-%m-%d_%H-%M-%S}
