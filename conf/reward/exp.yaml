# Reward, SPEC §8: r = r_perf - beta_du |u_k - u_{k-1}| - gamma_u u_k^2, terminal reward at the last step
defaults:
  - reward_schema
  - _self_
name: exp
alpha: 2.0       # exp
kappa: 10.0      # pro, lya
lambda_i: 0.1    # lya
alpha_err: 1.0   # lin
beta_du: 0.1
gamma_u: 1.0e-3
r_win: 10.0
r_fail: -10.0
e_max: 0.5
i_max: 10.0
shaping_gamma: 0.99 # pro, lya: kappa (V_k - shaping_gamma V_{k+1}); 1.0 = the paper's difference
cost: 10.0          # r -= cost * e_{k+1}^2: the tracking cost kept explicit (docs/learning.md)
du_penalty: square  # square: beta_du du^2 | abs: beta_du |du| (the paper)
