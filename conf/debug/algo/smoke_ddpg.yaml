# debug=smoke batch sizes for algo=ddpg
frames_per_batch: 200
updates_per_batch: 4
batch_size: 128
warmup_frames: 1200
buffer_size: 10000
