# @package _global_
# Training preset of ieee118 (picked by grid=ieee118; its greedy step: conf/greedy/ieee118.yaml): 54 plants,
# about 650-dim observation. Wider networks, a larger env batch than ieee39's and a time budget per seed on one
# core that includes the greedy step.
network_hidden: [256, 256]
algo:
  critic_features: dc     # the critics see each action's DC-predicted monitored loadings and loss change
exploration:
  uniform: 64             # the DC screen's uniform draws behind the actor's
env:
  batch_size: 32
  reward:
    e1: 4.0               # eq. 22's offset: above 1.5 x the nominal C_sys / E2 (gridrl.envs.transforms.safe_reward_floor)
collector:
  total_frames: 80000
time_budget_s: 1140
dataset:
  n_test: 2000
