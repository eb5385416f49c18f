# @package _global_
# The paper's grid at the smoke budget (debug=smoke): checks the whole pipeline in minutes.
#   python -m cps_bench.run -m experiment=smoke
defaults:
  - override /hydra/sweeper: grids
  - override /debug: smoke

hydra:
  sweeper:
    grids:
      - {controller: "pid,mpc", algo: "ppo,ddpg", reward: "exp,pro,lya,lin", seed: "0,1,2"}
      - {controller: "pid,mpc,adaptive,koopman", algo: none, seed: "0,1,2"}
  sweep:
    dir: multirun/smoke/${now:%Y-%m-%d_%H-%M-%S}

tracking:
  experiment: smoke
