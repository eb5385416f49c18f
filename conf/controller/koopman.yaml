# Koopman (EDMD with control) model + MPC on the lifted model, SPEC §7
defaults:
  - koopman_schema
  - _self_
name: koopman
n_features: 6
id_steps: 2000
id_episodes: 8
ridge: 1.0e-6
ny: 20
nu: 5
w: [1.0, 0.1]            # fixed MPC weights (w_y, w_du)
id_u_range: []           # excitation input range; [] = [u_min, min(u_max, 4 / K)]
action_scale: []
