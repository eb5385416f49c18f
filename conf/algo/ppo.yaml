# algo=ppo: schema and defaults in cps_bench/agents/ppo.py.
defaults:
  - ppo_schema
  - _self_
