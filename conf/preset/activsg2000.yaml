# @package _global_
# Training preset of activsg2000 (picked by grid=activsg2000): 2000 buses, a 9,634-dim observation.
# The networks learn on its 512 leading principal components (algo.observation_projection, fitted on
# the 4096 reset states that also give the standardisation; about 98 % of the standardised variance):
# without it one update at batch 256 costs about 1 s on one core (five networks and their targets
# multiply the full observation), with it the env's power flows (about 5 ms a row) set the pace.
# The replay buffer then holds 512-dim observations (50,000 transitions: about 0.2 GB).
network_hidden: [256, 256]
algo:
  observation_projection: 512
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
