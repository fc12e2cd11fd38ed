# @package _global_
# Training preset of ieee39 (picked by grid=ieee39): 10 plants, 160-dim observation; train.yaml's 128x128
# networks, 30k env steps.
collector:
  total_frames: 30000
dataset:
  n_test: 2000
  optimum: true           # the held-out split carries the AC-OPF optimum: the table's share of its loss reduction
