# channel=ideal: y_meas = y. The parameters stay (the noise attack scales channel.noise_std).
defaults:
  - channel_schema
  - _self_
name: ideal
enabled: false
