# attack=replay: the measurements of one window length before the attack, played back
# (cps_bench/envs/attacks/replay.py; model in docs/model.md). Held out of the training mix.
defaults:
  - attack_schema
  - _self_
name: replay
# replay plays back the record of one window length before the attack, so the attack starts
# late enough for a record to exist (the held-out scenario `replay` does the same)
onset_min: 0.3
