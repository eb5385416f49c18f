# Lossy network channel on the measurement path, SPEC §2 (noise -> dropout -> delay -> drift)
defaults:
  - channel_schema
  - _self_
name: lossy
enabled: true
noise_std: 0.01
p_drop: 0.05
max_delay: 2        # steps
drift_start: 0.3    # fraction of the episode
drift_rate: 2.0e-4  # bias added per step after drift_start
