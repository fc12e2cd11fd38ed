# @package _global_
# Training preset of activsg2000 (picked by grid=activsg2000): 2000 buses, about 9,500-dim
# observation. The replay buffer holds 50,000 transitions of two observations each (about 3.8 GB in
# float32); the env's power flows (about 5 ms a row) and the wide first layer set the pace: a time
# budget of 30 minutes per seed on one core.
network_hidden: [256, 256]
env:
  batch_size: 64
collector:
  total_frames: 200000
  frames_per_batch: 128
optim:
  utd_ratio: 0.25
time_budget_s: 1800
dataset:
  n_test: 2000
