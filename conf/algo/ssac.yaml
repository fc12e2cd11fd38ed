# SSAC with networks sized for 2 CPU cores (the paper's Table I is algo=ssac_paper)
name: ssac
safe: true
hidden: [128, 128]
activation: relu
normalize_observation: 4096  # standardise observations with statistics of this many reset states (0: off)
policy_average_decay: 0.998  # evaluate and save a Polyak average of the actor (0: the live actor)
value_network: false      # true: SAC v1 with a state-value network (paper eqs. 8-11)
gamma: 0.99
tau: 0.005
alpha: 0.006
fixed_alpha: true
target_entropy: auto
cost_limit: 0.01          # c_bar: per-step overflow count allowed (C_bar = (1 - gamma^T)/(1 - gamma) c_bar)
cost_estimate: critic     # critic | episodes
lagrange_init: 0.0
lagrange_updater: gradient  # gradient (eq. 16) | pid
lagrange_lr: 0.01
