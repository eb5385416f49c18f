# @package _global_
# The paper study in the paper's literal setup. The task: the paper's attack window (50-70 %
# of every episode), its one reference step (1 -> 2 at 5 s), no process disturbance, the
# clock s_k in the observation. The learning: the action increments the parameters, the
# paper's observation, the paper's rewards (kappa (V_k - V_{k+1}), beta |du|, no explicit
# tracking cost), critics on the actor's observation, DDPG's replay buffer normalised when
# collected. Compare with experiment=paper (the default benchmark and learning setup). A
# fixed window with the clock observed is a task a schedule in time can win: the report's
# clock canary (mpc_clock) measures how much.
#   python -m cps_bench.run -m experiment=paper_literal hydra/launcher=joblib
# A single run in the literal setup: add experiment=paper_literal to its overrides
# (the algorithm keys are set by the grid below; for one run add
# algo.critic=actor_obs, and for DDPG algo.obs_norm=stored).
defaults:
  - paper
  - override /disturbance: none
  - _self_

episode:
  reference: paper

attack:
  timing: fixed

controller:
  action_mode: increment
  obs: paper
  obs_clock: true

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
      # the tuned constants and the clock canary: on this task the canary should find a leak
      - {controller: "${cps_bench.choices:controller,tunable}", controller.tuning: tuned, algo: none, seed: "0,1,2,3,4"}
      - {controller: mpc, controller.tuning: clock, algo: none, seed: "0,1,2,3,4"}
  sweep:
    dir: multirun/paper_literal/${now:%Y-%m-%d_%H-%M-%S}

tracking:
  experiment: paper_literal
