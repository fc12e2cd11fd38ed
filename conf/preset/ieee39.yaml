# @package _global_
# Training preset of ieee39 (picked by grid=ieee39): 10 plants, 160-dim observation; 128x128 networks
# (train.yaml's network_hidden), 30k env steps (about 6 min on one core).
collector:
  total_frames: 30000
dataset:
  n_test: 2000
