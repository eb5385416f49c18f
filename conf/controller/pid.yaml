# RL-PID / fixed PID, SPEC §5
defaults:
  - pid_schema
  - _self_
name: pid
tuning: manual                # manual: gains_init | simc: SIMC gains from the nominal model
gains_init: [1.0, 0.5, 0.05]  # Kp, Ki, Kd
gains_min: [0.0, 0.0, 0.0]
gains_max: [10.0, 10.0, 2.0]
action_scale: [0.1, 0.1, 0.02]  # Delta: the agent's gain increment per step is in [-Delta, Delta]
action_mode: residual     # residual | increment (the paper) | log_increment (mean-reverting)
residual_scale: [0.7, 0.7, 0.7]  # c: log Kp, Ki, Kd = log of the start + c a, a in [-1, 1]
revert: 0.05              # log_increment: pull of log(theta/theta_0) back to 0 per step
obs: extended             # extended | paper (innovation, its running means, hold count, integral, log parameters)
alpha_d: 0.2
i_max: 10.0
simc_tau_c: 1.0
