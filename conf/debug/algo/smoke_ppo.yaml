# debug=smoke batch sizes for algo=ppo: 4 envs x 300 steps per batch, 4 batches
frames_per_batch: 1200
minibatch_size: 300
epochs: 4
