# @package _global_
# Training preset of ieee118 (picked by grid=ieee118): 54 plants, about 650-dim observation.
# Wider networks, a larger env batch (the power flows are 3x dearer than ieee39's) and a time budget
# of 20 minutes per seed on one core, the greedy step's included.
# Eq. 22's offset E1 = 4: with the default 1, the nominal 145 MW of losses / E2 = 100 make every safe
# reward negative, below a small overflow's, and plain SAC learns to overflow (safe_reward_floor).
# The critics see each action's DC-predicted monitored loadings and loss change (algo.critic_features=dc,
# gridrl.envs.features): seed 8 at 16,384 env steps, share of the optimum's loss reduction on the 2000
# test snapshots 0.336 -> 0.701 (SSAC), 0.489 -> 0.734 (SAC), every snapshot solved; the five seeds at 28,672
# steps 0.62-0.75 (SSAC) and 0.70-0.77 (SAC) (docs/results/ieee118).
# After the last collection 1000 deterministic actor updates in 4 validated rounds (algo.greedy_updates,
# gridrl.training.loop.greedy_improvement), on the DC model's loss change and loading penalty in place of the
# reward critics (algo.greedy_objective=dc; SSAC's cost critic weighs in): the probe's seeds 10 / 22 at
# 17,024 steps 0.479 -> 0.904 / 0.564 -> 0.926 of the optimum's loss reduction (on the critics 0.479, kept
# nothing; on both 0.739 for seed 22); see the README. The budget leaves about a minute for it: 20 in all.
# The DC objective's frequency term (algo.greedy_dc_freq_margin, 0.8 of the tolerance) keeps the loss
# reduction's surplus from pushing delta f past 0.02 Hz: the five seeds 100 % and 0.91-0.92 (session 11).
# Uniform draws behind the actor's in the DC screen (algo.screen_uniform): 2-6 training overflows per run.
network_hidden: [256, 256]
algo:
  critic_features: dc
  greedy_updates: 1000
  greedy_objective: dc
  screen_uniform: 64
env:
  batch_size: 32
  reward:
    e1: 4.0
collector:
  total_frames: 80000
time_budget_s: 1140
dataset:
  n_test: 2000
