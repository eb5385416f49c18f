# DDPG (cps_bench/agents/ddpg.py): deterministic actor, Q critic, target nets, replay buffer.
defaults:
  - ddpg_schema
  - _self_
name: ddpg
frames_per_batch: 320    # collected between updates (train.num_envs x 20 steps)
updates_per_batch: 8     # gradient steps after each batch
batch_size: 256          # transitions per gradient step
buffer_size: 200000
warmup_frames: 4800      # collected with the noisy initial actor before the first update
lr_actor: 1.0e-4
lr_critic: 3.0e-4
gamma: 0.99
tau: 0.005               # soft update of the target networks
loss_function: l2        # critic regression: l2 | smooth_l1 (Huber)
policy_delay: 1          # actor and target update every policy_delay critic steps
action_l2: 1.0           # actor loss += action_l2 * mean(a^2), a in [-1, 1]: a pull towards
                         # the fixed controller (a = 0); 0 = plain DDPG
max_grad_norm: 1.0
noise: ou                # ou (Ornstein-Uhlenbeck) | gaussian (additive)
noise_sigma: 0.3         # in units of the action bound (the actor acts in [-1, 1])
noise_end: 0.1           # final noise as a fraction of the initial one
noise_anneal: 0.8        # fraction of train.total_frames over which the noise is annealed
ou_theta: 0.15
ou_dt: 0.1
hidden: [64, 64]
time_limit_terminal: true  # the episode's time limit is terminal (s_k = k/N is observed)
checkpoint_buffer: true  # keep the replay buffer in checkpoint.pt
critic: privileged       # privileged | actor_obs: Q also sees the true error and the attack flag
obs_norm: sample         # sample (raw stored, normalised when sampled) | stored (normalised
                         # when collected) | frozen (normaliser frozen after the warm-up)
