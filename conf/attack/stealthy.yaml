# attack=stealthy: a bias kept below a fraction of the detector's threshold by an attacker
# that knows the detector (cps_bench/envs/attacks/stealthy.py; model in docs/attacks.md).
# Held out of the training mix.
defaults:
  - attack_schema
  - _self_
name: stealthy
