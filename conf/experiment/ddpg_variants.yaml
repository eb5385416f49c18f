# @package _global_
# DDPG next to its variants (docs/usage.md "Learning"): plain DDPG (algo.action_l2=0, no pull toward
# the zero action) and the replay buffer normalised with statistics frozen after warm-up
# (algo.obs_norm=frozen), RL-PID and RL-MPC with reward=lya, with the fixed starts, seeds 0-4.
# The default DDPG (action_l2=1, obs_norm=sample) is in experiment=paper / learning.
#   python -m cps_bench.run -m experiment=ddpg_variants hydra/launcher=joblib
defaults:
  - learning
  - _self_

hydra:
  sweeper:
    grids:
      - {controller: "${cps_bench.choices:controller,tunable}", algo: none, seed: "0,1,2,3,4"}
      - {controller: pid, controller.tuning: simc, algo: none, seed: "0,1,2,3,4"}
      - {controller: "${cps_bench.choices:controller,tunable}", algo: ddpg, algo.action_l2: 0.0, reward: lya, seed: "0,1,2,3,4"}
      - {controller: "${cps_bench.choices:controller,tunable}", algo: ddpg, algo.obs_norm: frozen, reward: lya, seed: "0,1,2,3,4"}
  sweep:
    dir: multirun/ddpg_variants/${now:%Y-%m-%d_%H-%M-%S}

tracking:
  experiment: ddpg_variants
