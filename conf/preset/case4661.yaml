# @package _global_
# Training preset of case4661 (picked by grid=case4661; its greedy step: conf/greedy/case4661.yaml): 4661 buses,
# 631 plants, a 19,058-dim observation; activsg2000's recipe with a longer collection.
network_hidden: [256, 256]
algo:
  observation_projection: 512  # the networks learn on the leading principal components of the standardised
                               #   reset states (the replay buffer holds 512-dim observations)
  alpha: 3.0e-4           # the entropy bonus sums over the action's 631 dimensions
  critic_features: dc     # the critics see each action's DC-predicted monitored loadings and loss change (from
                          #   the DC state the replay buffer keeps beside the projected observation)
exploration:
  uniform: 64             # the DC screen's uniform draws behind the actor's
env:
  batch_size: 64
  reward:
    e1: 6.0               # above 1.5 x the nominal C_sys / E2 (gridrl.envs.transforms.safe_reward_floor)
    e2: 250.0             # MW of losses per unit of reward, for 786 MW of nominal losses (also the loss term's
                          #   weight against the loading penalty in the greedy step's DC objective)
collector:
  total_frames: 200000
  frames_per_batch: 128
optim:
  utd_ratio: 0.25
eval:
  every_frames: 1000      # half the paper's rate: each evaluation also writes the 1.7 GB checkpoint
time_budget_s: 2100
dataset:
  n_test: 2000
