# Indirect self-tuning regulator: RLS with forgetting + pole-placement PI, SPEC §7
defaults:
  - adaptive_schema
  - _self_
name: adaptive
forgetting: 0.99
p0: 100.0
theta0: [0.9, 0.1]       # initial (a, b) estimate
cl_time_constant: 1.0    # desired closed-loop time constant (s)
cl_damping: 1.0
i_max: 10.0
gain_max: 10.0          # designed kp, ki are clamped to [0, gain_max]
dead_zone: 0.03         # RLS update only when |y_meas_k - y_meas_{k-1}| > dead_zone (3 sigma_n)
action_scale: []
