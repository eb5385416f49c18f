# plant=tank: a tank with square-root outflow, A dh/dt = u - c sqrt(h), c drawn per episode;
# the controllers use the model linearised at plant.h_op.
# Fields and defaults: TankConfig in cps_bench/envs/plants/tank.py; docs/model.md.
defaults:
  - tank_schema
  - _self_
