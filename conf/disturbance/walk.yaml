# disturbance=walk: the slow random-walk load only (cps_bench/envs/disturbances/walk.py).
defaults:
  - disturbance_schema
  - _self_

name: walk
kinds: [walk]
