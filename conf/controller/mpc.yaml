# RL-MPC / fixed MPC, SPEC §6
defaults:
  - mpc_schema
  - _self_
name: mpc
ny: 20
nu: 5
w_init: [1.0, 0.1]     # w_y, w_du
w_min: [0.1, 0.01]
w_max: [100.0, 10.0]
action_scale: [1.0, 0.1]
i_max: 10.0
solver: fast           # fast (batched exact QP) | clarabel (direct API) | cvxpy (reference)
