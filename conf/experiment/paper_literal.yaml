# @package _global_
# The paper study with the paper's literal learning setup: the action increments the
# parameters, the paper's observation, the paper's rewards (kappa (V_k - V_{k+1}), beta |du|,
# no explicit tracking cost), critics on the actor's observation, DDPG's replay buffer
# normalised when collected. Compare with experiment=paper (the defaults).
#   python -m cps_bench.run -m experiment=paper_literal hydra/launcher=joblib
# A single run in the literal setup: add experiment=paper_literal to its overrides
# (the algorithm keys are set by the grid below; for one run add
# algo.critic=actor_obs, and for DDPG algo.obs_norm=stored).
defaults:
  - paper
  - _self_

controller:
  action_mode: increment
  obs: paper

reward:
  shaping_gamma: 1.0
  cost: 0.0
  du_penalty: abs

hydra:
  sweeper:
    grids:
      - {controller: "${cps_bench.choices:controller,tunable}", algo: ppo, algo.critic: actor_obs, reward: "${cps_bench.choices:reward}", seed: "0,1,2,3,4"}
      - {controller: "${cps_bench.choices:controller,tunable}", algo: ddpg, algo.critic: actor_obs, algo.obs_norm: stored, reward: "${cps_bench.choices:reward}", seed: "0,1,2,3,4"}
      - {controller: "${cps_bench.choices:controller}", algo: none, seed: "0,1,2,3,4"}
      - {controller: pid, controller.tuning: simc, algo: none, seed: "0,1,2,3,4"}
  sweep:
    dir: multirun/paper_literal/${now:%Y-%m-%d_%H-%M-%S}

tracking:
  experiment: paper_literal
