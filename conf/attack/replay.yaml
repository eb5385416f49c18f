# Attack parameters, SPEC §3. Every option carries them all; name selects the type a single run applies.
defaults:
  - attack_schema
  - _self_
name: replay
start: 0.5       # k_a as a fraction of the episode
end: 0.7         # k_b
target: sensor   # sensor | actuator
rate: 0.1        # drift: bias slope (units/s)
gain: 20.0       # noise: std = gain * channel.noise_std
bias: 0.5        # fdi: injected offset
