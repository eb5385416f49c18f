# First-order LPV plant, SPEC §1: x+ = (1 - Ts/tau) x + (Ts K / tau) u
defaults:
  - plant_schema
  - _self_
name: lpv
Ts: 0.1
K: 1.5
tau_mean: 2.0
tau_std: 0.5
tau_schedule: episode   # episode: tau drawn once per episode | sinusoid: tau_k = mean + std sin(2 pi k Ts / tau_period + phi)
tau_period: 10.0
u_min: 0.0
u_max: 10.0
x0: 0.0
