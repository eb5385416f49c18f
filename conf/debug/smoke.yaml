# @package _global_
# Tiny budget for tests and CI: trains and evaluates one configuration in a few seconds.
# The algorithm's batch sizes for it are in conf/debug/algo/smoke_<algo>.yaml (selected by
# the "optional debug/algo@algo: ${debug}_${algo}" entry of conf/config.yaml).
train:
  total_frames: 4800
  num_envs: 4
  checkpoint_every: 2
  checkpoint_interval_s: 0  # every 2nd iteration: the tests kill and resume runs there
  progress: false

eval:
  episodes: 2

controller:  # the offline searches of controller.tuning=tuned | clock, at a toy size
  search_episodes: 2
  search_points: 3
  search_rounds: 1
