# The paper's Table I networks (sized for a GPU).
# "Temperature 0.006" is the fixed alpha; "maximum entropy 0.1" is read as the target entropy
# (per action dimension x n_actions is not stated; used only with fixed_alpha: false).
# Batch 256, lr 0.001 and the replay buffer of 50,000 are set by optim=paper buffer=paper.
defaults:
  - ssac
  - _self_
name: ssac_paper
hidden: [2048, 1024, 512]
activation: relu
normalize_observation: 4096  # standardise observations with statistics of this many reset states (0: off)
policy_average_decay: 0.998  # evaluate and save a Polyak average of the actor (0: the live actor)
value_network: true
gamma: 0.99
tau: 0.0002
alpha: 0.006
fixed_alpha: true
target_entropy: 0.1
lagrange_init: 0.0
