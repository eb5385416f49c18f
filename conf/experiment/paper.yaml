# @package _global_
# The paper's study: RL-PID and RL-MPC x PPO and DDPG x the four rewards (48 trained
# runs), plus the four baselines (12 runs), x seeds 0, 1, 2, at the default budgets.
#   python -m cps_bench.run -m experiment=paper hydra/launcher=joblib
defaults:
  - override /hydra/sweeper: grids

hydra:
  sweeper:
    grids:
      - {controller: "${cps_bench.choices:controller,tunable}", algo: "${cps_bench.choices:algo,trains}", reward: "${cps_bench.choices:reward}", seed: "0,1,2"}
      - {controller: "${cps_bench.choices:controller}", algo: none, seed: "0,1,2"}
  sweep:
    dir: multirun/paper/${now:%Y-%m-%d_%H-%M-%S}

tracking:
  experiment: paper
