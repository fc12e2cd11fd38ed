# @package _global_
# ieee39's emergency family (a training option: recipes/train.py +emergency=ieee39): the bundled grid
# ieee39_emergency (loads at 115-120 %, where about half the bipole blocks cannot be covered within the limits by
# re-dispatch alone; the receiving area's seven load buses sheddable up to 10 % of their demand). The DC model
# covers re-dispatch only (the observation carries no load a shed share applies to), so its runs are SSAC as in
# the paper: no DC screen, no DC critic features, no greedy step
defaults:
  - override /grid: ieee39_emergency
  - override /exploration: none
  - override /greedy: none
algo:
  critic_features: none
env:
  reward:
    e1: 30.0    # above 1.5 x the nominal losses plus shed_weight x the 286 MW that can be shed, over E2
                #   (gridrl.envs.transforms.safe_reward_floor: 0.74 here)
collector:
  total_frames: 30000     # ieee39's preset (conf/preset/ieee39.yaml)
dataset:
  n_test: 2000
  optimum: true           # the held-out split carries the AC-OPF optimum and its shed MW
