# attack=covert: an input injection with the nominal model's response removed from the
# measurement (cps_bench/envs/attacks/covert.py; model in docs/attacks.md). Held out of the
# training mix; it acts on the input.
defaults:
  - attack_schema
  - _self_
name: covert
target: actuator
