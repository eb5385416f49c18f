# controller=adaptive: schema and defaults in cps_bench/controllers/adaptive_wrapper.py (model in docs/model.md).
defaults:
  - adaptive_schema
  - _self_
