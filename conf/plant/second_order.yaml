# plant=second_order: two lags in series, K / ((tau1 s + 1)(tau2 s + 1)), tau1 and tau2 drawn
# per episode; only y = x2 is measured (the MPC runs a Kalman filter).
# Fields and defaults: SecondOrderConfig in cps_bench/envs/plants/second_order.py; docs/model.md.
defaults:
  - second_order_schema
  - _self_
