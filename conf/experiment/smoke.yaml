# @package _global_
# The paper's grid at the smoke budget (debug=smoke), as seed sets of seeds 0-2 like
# experiment=paper: checks the whole pipeline in minutes.
#   python -m cps_bench.run -m experiment=smoke
defaults:
  - override /hydra/sweeper: grids
  - override /debug: smoke

hydra:
  sweeper:
    grids:
      - {controller: "${cps_bench.choices:controller,tunable}", algo: "${cps_bench.choices:algo,trains}", reward: "${cps_bench.choices:reward}", seeds: "[0,1,2]"}
      - {controller: "${cps_bench.choices:controller}", algo: none, seeds: "[0,1,2]"}
      - {controller: mpc, controller.tuning: tuned, algo: none, seeds: "[0,1,2]"}
      - {controller: mpc, controller.tuning: clock, algo: none, seeds: "[0,1,2]"}
  sweep:
    dir: multirun/smoke/${now:%Y-%m-%d_%H-%M-%S}

tracking:
  experiment: smoke
