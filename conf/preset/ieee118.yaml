# @package _global_
# Training preset of ieee118 (picked by grid=ieee118): 54 plants, about 650-dim observation.
# Wider networks, a larger env batch (the power flows are 3x dearer than ieee39's) and a time budget
# of 20 minutes per seed on one core.
# Eq. 22's offset E1 = 4: with the default 1, the nominal 145 MW of losses / E2 = 100 make every safe
# reward negative, below a small overflow's, and plain SAC learns to overflow (safe_reward_floor).
# The critics see each action's DC-predicted monitored loadings and loss change (algo.critic_features=dc,
# gridrl.envs.features): seed 8 at 16,384 env steps, share of the optimum's loss reduction on the 2000
# test snapshots 0.336 -> 0.701 (SSAC), 0.489 -> 0.734 (SAC), every snapshot solved; the five seeds at 28,672
# steps 0.62-0.75 (SSAC) and 0.70-0.77 (SAC) (docs/results/ieee118).
# After the last collection 1000 deterministic actor updates on the final critics, in 4 validated rounds
# (algo.greedy_updates, gridrl.training.loop.greedy_improvement; 40-90 s): see the README.
network_hidden: [256, 256]
algo:
  critic_features: dc
  greedy_updates: 1000
env:
  batch_size: 32
  reward:
    e1: 4.0
collector:
  total_frames: 80000
time_budget_s: 1200
dataset:
  n_test: 2000
