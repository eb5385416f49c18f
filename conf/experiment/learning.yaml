# @package _global_
# Does learning help? (docs/learning.md): RL-PID and RL-MPC x PPO and DDPG with reward=lya
# and the fixed starts (fixed PID, SIMC PID, fixed MPC), seeds 0-4, 16 evaluation episodes
# per scenario, at the defaults. experiment=learning_literal is the same in the paper's setup.
#   python -m cps_bench.run -m experiment=learning hydra/launcher=joblib
defaults:
  - paper
  - _self_

hydra:
  sweeper:
    grids:
      - {controller: "${cps_bench.choices:controller,tunable}", algo: "${cps_bench.choices:algo,trains}", reward: lya, seed: "0,1,2,3,4"}
      - {controller: "${cps_bench.choices:controller,tunable}", algo: none, seed: "0,1,2,3,4"}
      - {controller: pid, controller.tuning: simc, algo: none, seed: "0,1,2,3,4"}
      - {controller: "${cps_bench.choices:controller,tunable}", controller.tuning: tuned, algo: none, seed: "0,1,2,3,4"}
  sweep:
    dir: multirun/learning/${now:%Y-%m-%d_%H-%M-%S}

tracking:
  experiment: learning
