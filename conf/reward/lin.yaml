# reward=lin: schema, defaults and r_perf in cps_bench/envs/rewards/lin.py (model in docs/model.md).
defaults:
  - lin_schema
  - _self_
