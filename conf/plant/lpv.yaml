# plant=lpv: the first-order LPV plant, x+ = (1 - Ts/tau) x + (Ts K / tau) u.
# Fields and defaults: PlantConfig in cps_bench/config/schema.py; the model: docs/model.md.
defaults:
  - lpv_schema
  - _self_
