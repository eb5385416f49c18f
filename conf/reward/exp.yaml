# reward=exp: schema, defaults and r_perf in cps_bench/envs/rewards/exp.py (model in docs/model.md).
defaults:
  - exp_schema
  - _self_
