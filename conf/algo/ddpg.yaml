# algo=ddpg: schema and defaults in cps_bench/agents/ddpg.py.
defaults:
  - ddpg_schema
  - _self_
