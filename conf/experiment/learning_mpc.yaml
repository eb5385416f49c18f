# @package _global_
# The RL-MPC half of experiment=learning (trained RL-MPC with reward=lya and the fixed MPC,
# seeds 0-4): python -m cps_bench.run -m experiment=learning_mpc hydra/launcher=joblib
defaults:
  - learning
  - _self_

hydra:
  sweeper:
    grids:
      - {controller: mpc, algo: "${cps_bench.choices:algo,trains}", reward: lya, seed: "0,1,2,3,4"}
      - {controller: mpc, algo: none, seed: "0,1,2,3,4"}
  sweep:
    dir: multirun/learning_mpc/${now:%Y-%m-%d_%H-%M-%S}
