# channel=lossy: noise -> dropout -> delay -> drift on the measurement path.
# Fields and defaults: ChannelConfig in cps_bench/config/schema.py; the model: docs/model.md.
defaults:
  - channel_schema
  - _self_
