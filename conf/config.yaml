# cps_bench — composed config. Groups: one file per CLI value (conf/<group>/<option>.yaml).
defaults:
  - base_config
  - _self_  # before the groups, so debug/ and experiment/ (@package _global_) override it
  - plant: lpv
  - channel: lossy
  - attack: none
  - controller: pid
  - algo: none
  - reward: lya
  - detector: none
  - debug: null
  - optional debug/algo@algo: ${debug}_${algo}  # algorithm part of a debug budget
  - experiment: null

seed: 0

episode:
  steps: 300            # N = 30 s at Ts = 0.1 s
  ref_times: [0.0, 5.0] # reference r = 1.0 for t < 5 s, then 2.0
  ref_values: [1.0, 2.0]

train:
  total_frames: 96000 # budget of algo=ppo|ddpg (ignored by algo=none)
  num_envs: 16
  attacks: [none, drift, noise, dos, fdi]
  magnitudes: random  # each training episode draws its magnitudes from attack.*_range

eval:
  episodes: 16
  scenarios: [none, drift, noise, dos, fdi]  # in-distribution: nominal magnitudes, random timing
  # held-out (never in train.attacks), see cps_bench/scenarios.py
  heldout: [fdi_strong, drift_fast, fdi_long, drift_act, noise_act, dos_act, fdi_act, replay]

kpi:
  pre_window: 5.0
  post_delay: 3.0
  e_tol: 0.1
  mam_limits: [0.0, 4.0]

tracking:
  uri: ""               # empty: sqlite:///<repo>/mlruns/mlflow.db
  experiment: cps_bench

hydra:
  callbacks:
    sweep:   # parent MLflow run, store creation before jobs start, report at the end
      _target_: cps_bench.sweep.SweepCallback
  job:
    chdir: false
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${controller.name}_${algo.name}_${reward.name}_s${seed}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}_${controller.name}_${algo.name}_${reward.name}_s${seed}
