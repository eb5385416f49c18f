# reward=pro: schema, defaults and r_perf in cps_bench/envs/rewards/pro.py (model in docs/model.md).
defaults:
  - pro_schema
  - _self_
