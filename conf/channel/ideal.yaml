# Ideal channel: y_meas = y. The parameters stay (the noise attack scales channel.noise_std).
defaults:
  - channel_schema
  - _self_
name: ideal
enabled: false
noise_std: 0.01
p_drop: 0.05
max_delay: 2
drift_start: 0.3
drift_rate: 2.0e-4
