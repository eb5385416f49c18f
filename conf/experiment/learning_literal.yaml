# @package _global_
# experiment=learning in the paper's literal setup (see paper_literal.yaml).
#   python -m cps_bench.run -m experiment=learning_literal hydra/launcher=joblib
defaults:
  - paper_literal
  - _self_

hydra:
  sweeper:
    grids:
      - {controller: "${cps_bench.choices:controller,tunable}", algo: ppo, algo.critic: actor_obs, reward: lya, seed: "0,1,2,3,4"}
      - {controller: "${cps_bench.choices:controller,tunable}", algo: ddpg, algo.critic: actor_obs, algo.obs_norm: stored, reward: lya, seed: "0,1,2,3,4"}
      - {controller: "${cps_bench.choices:controller,tunable}", algo: none, seed: "0,1,2,3,4"}
      - {controller: pid, controller.tuning: simc, algo: none, seed: "0,1,2,3,4"}
  sweep:
    dir: multirun/learning_literal/${now:%Y-%m-%d_%H-%M-%S}

tracking:
  experiment: learning_literal
