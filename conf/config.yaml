# cps_bench — composed config. Groups: one file per CLI value (conf/<group>/<option>.yaml).
defaults:
  - base_config
  - plant: lpv
  - channel: lossy
  - attack: none
  - controller: pid
  - algo: none
  - reward: lya
  - debug: null
  - experiment: null
  - _self_

seed: 0

episode:
  steps: 300            # N = 30 s at Ts = 0.1 s
  ref_times: [0.0, 5.0] # reference r = 1.0 for t < 5 s, then 2.0
  ref_values: [1.0, 2.0]

train:
  num_envs: 16
  attacks: [none, drift, noise, dos, fdi]

eval:
  episodes: 8
  scenarios: [none, drift, noise, dos, fdi]

kpi:
  pre_window: 5.0
  post_delay: 3.0
  e_tol: 0.1
  mam_limits: [0.0, 4.0]

tracking:
  uri: ""               # empty: sqlite:///<repo>/mlruns/mlflow.db
  experiment: cps_bench

hydra:
  job:
    chdir: false
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${controller.name}_${algo.name}_${reward.name}_s${seed}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}_${controller.name}_${algo.name}_${reward.name}_s${seed}
