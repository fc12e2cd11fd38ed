# @package _global_
# ieee118's emergency family (a training option: recipes/train.py +emergency=ieee118): the bundled grid
# ieee118_emergency (the receiving area's largest unit out and the infeed displacing generation system-wide, so
# that about half the blocks cannot be covered within the flowgate's limit by re-dispatch alone; area 2's eight
# largest load buses sheddable up to 25 % of their demand). As ieee39's family: SSAC as in the paper, no DC
# screen, no DC critic features, no greedy step (the DC model covers re-dispatch only)
defaults:
  - override /grid: ieee118_emergency
  - override /exploration: none
  - override /greedy: none
network_hidden: [256, 256]  # ieee118's preset (conf/preset/ieee118.yaml)
algo:
  critic_features: none
env:
  batch_size: 32
  reward:
    e1: 30.0    # above 1.5 x the nominal losses plus shed_weight x the 241 MW that can be shed, over E2
                #   (gridrl.envs.transforms.safe_reward_floor: 3.7 here)
collector:
  total_frames: 80000
time_budget_s: 1140
dataset:
  n_test: 2000
  optimum: true           # the held-out split carries the AC-OPF optimum and its shed MW
