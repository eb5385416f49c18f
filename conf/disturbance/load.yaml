# disturbance=load (the default): load steps and a slow random walk, summed (cps_bench/envs/disturbances/).
defaults:
  - disturbance_schema
  - _self_

name: load
kinds: [step, walk]
