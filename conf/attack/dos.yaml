# attack=dos: the attack type of a single run (cps_bench/envs/attacks/dos.py; parameters and
# defaults in the schemas there and in cps_bench/config/schema.py AttackConfig, model in docs/model.md).
defaults:
  - attack_schema
  - _self_
name: dos
