# PPO (cps_bench/agents/ppo.py): clipped surrogate, GAE, tanh-Gaussian actor on the action bounds.
defaults:
  - ppo_schema
  - _self_
name: ppo
frames_per_batch: 4800  # one collector batch over all train.num_envs episodes (16 x 300 steps)
minibatch_size: 1200    # must divide frames_per_batch
epochs: 10              # passes over each batch
lr: 3.0e-4
anneal_lr: true         # linear decay to 0 over train.total_frames
gamma: 0.99
gae_lambda: 0.95
clip_epsilon: 0.2
entropy_coef: 1.0e-3
critic_coef: 0.5
max_grad_norm: 0.5
init_std: 0.5           # initial std of the pre-tanh Gaussian (the action is scaled to +-Delta)
hidden: [64, 64]
time_limit_terminal: true  # the episode's time limit is terminal (s_k = k/N is observed)
compile: false          # torch.compile the update step
critic: privileged       # privileged | actor_obs: the value also sees the true error and the attack flag
