# @package _global_
# Training preset of ieee39 (picked by grid=ieee39): 10 plants, 160-dim observation. The defaults of
# train.yaml are this grid's: 128x128 networks, 40k env steps (about 8 min on one core).
dataset:
  n_test: 2000
