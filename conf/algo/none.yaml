# algo=none: schema and defaults in cps_bench/agents/none.py.
defaults:
  - none_schema
  - _self_
