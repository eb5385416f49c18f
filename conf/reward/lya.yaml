# reward=lya: schema, defaults and r_perf in cps_bench/envs/rewards/lya.py (model in docs/model.md).
defaults:
  - lya_schema
  - _self_
