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
action_mode: residual     # residual | increment (the paper) | log_increment (mean-reverting)
residual_scale: [2.0]         # c: log w_du = log w_du_0 + c a, a in [-1, 1] (w_y stays)
revert: 0.05              # log_increment: pull of log(theta/theta_0) back to 0 per step
obs: extended             # extended | paper (innovation, its running means, hold count, integral, log parameters)
i_max: 10.0
solver: fast           # fast (batched exact QP) | clarabel (direct API) | cvxpy (reference)
