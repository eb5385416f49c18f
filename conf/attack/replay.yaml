# attack=replay: the measurements of one window length before the attack, played back
# (cps_bench/envs/attacks/replay.py; model in docs/model.md). Held out of the training mix.
defaults:
  - attack_schema
  - _self_
name: replay
