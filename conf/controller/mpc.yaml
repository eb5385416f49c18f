# controller=mpc: schema and defaults in cps_bench/controllers/mpc.py (model in docs/model.md).
defaults:
  - mpc_schema
  - _self_
