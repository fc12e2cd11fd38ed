# @package _global_
# Training preset of activsg2000 (picked by grid=activsg2000): 2000 buses, a 9,634-dim observation.
# The networks learn on its 512 leading principal components (algo.observation_projection, fitted on
# the 4096 reset states that also give the standardisation; about 98 % of the standardised variance):
# without it one update at batch 256 costs about 1 s on one core (five networks and their targets
# multiply the full observation), with it the env's power flows (about 5 ms a row) set the pace.
# The replay buffer then holds 512-dim observations (50,000 transitions: about 0.2 GB).
# Eq. 22 on 1,550 MW of nominal losses: E2 = 1000 MW per unit keeps the reward's range that of the
# smaller grids and E1 = 4 keeps every safe decision's reward above an overflow's (1 + about 2 x the
# nominal C_sys / E2; gridrl.envs.transforms.safe_reward_floor). alpha is lowered with the action count
# (544 plants): the entropy bonus sums over the action's dimensions.
network_hidden: [256, 256]
# The DC screen (SSAC) puts 64 uniform draws behind the actor's: without them the first 512 policy steps met
# 238-440 overflows in three runs (every draw of the actor predicted to overflow), with them none (README,
# "Learning safely").
algo:
  observation_projection: 512
  alpha: 3.0e-4
  screen_uniform: 64
env:
  batch_size: 64
  reward:
    e1: 4.0
    e2: 1000.0
collector:
  total_frames: 200000
  frames_per_batch: 128
optim:
  utd_ratio: 0.25
time_budget_s: 1800
dataset:
  n_test: 2000
