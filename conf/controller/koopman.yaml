# controller=koopman: schema and defaults in cps_bench/controllers/koopman_wrapper.py (model in docs/model.md).
defaults:
  - koopman_schema
  - _self_
