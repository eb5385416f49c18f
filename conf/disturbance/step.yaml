# disturbance=step: load steps at Poisson arrival times only (cps_bench/envs/disturbances/step.py).
defaults:
  - disturbance_schema
  - _self_

name: step
kinds: [step]
