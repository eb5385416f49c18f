# cps_bench — composed config. Groups: one file per CLI value (conf/<group>/<option>.yaml).
defaults:
  - base_config
  - _self_  # before the groups, so debug/ and experiment/ (@package _global_) override it
  - plant: lpv
  - channel: lossy
  - attack: none
  - disturbance: load
  - controller: pid
  - algo: none
  - reward: lya
  - detector: none
  - debug: null
  - optional debug/algo@algo: ${debug}_${algo}  # algorithm part of a debug budget
  - experiment: null

# Every value's default is in its schema (cps_bench/config/schema.py and the registered modules);
# `python -m cps_bench.run --cfg job` prints the composed config.

hydra:
  callbacks:
    sweep:   # parent MLflow run, store creation before jobs start, report at the end
      _target_: cps_bench.runner.sweep.SweepCallback
  job:
    chdir: false
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${controller.name}_${algo.name}_${reward.name}_${cps_bench.seed_label:${seed},${seeds}}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}_${controller.name}_${algo.name}_${reward.name}_${cps_bench.seed_label:${seed},${seeds}}
