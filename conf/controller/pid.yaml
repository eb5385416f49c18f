# controller=pid: schema and defaults in cps_bench/controllers/pid.py (model in docs/model.md).
defaults:
  - pid_schema
  - _self_
