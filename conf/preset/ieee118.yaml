# @package _global_
# Training preset of ieee118 (picked by grid=ieee118): 54 plants, about 650-dim observation.
# Wider networks, a larger env batch (the power flows are 3x dearer than ieee39's) and a time budget
# of 20 minutes per seed on one core.
network_hidden: [256, 256]
env:
  batch_size: 32
collector:
  total_frames: 80000
time_budget_s: 1200
dataset:
  n_test: 2000
