# SSAC with networks sized for 2 CPU cores (the paper's Table I is algo=ssac_paper)
name: ssac
safe: true
hidden: ${network_hidden}     # per grid (conf/preset/<grid>.yaml); ssac_paper sets its own
activation: relu
normalize_observation: 4096  # standardise observations with statistics of this many reset states (0: off)
observation_projection: 0    # > 0: principal components of the standardised reset states the networks learn on
                             #   (a frozen first layer of the deployed actor; conf/preset/activsg2000.yaml)
critic_features: none        # dc: both critics also get the action's DC-predicted monitored loadings and loss
                             #   change (gridrl.envs.features; beyond the paper; the actor is unchanged)
policy_average_decay: 0.998  # evaluate and save a Polyak average of the actor (0: the live actor)
value_network: false      # true: SAC v1 with a state-value network (paper eqs. 8-11)
gamma: 0.99
tau: 0.005
alpha: 0.006
fixed_alpha: true
target_entropy: auto
cost_limit: 0.01          # c_bar: per-step overflow count allowed (budget T c_bar on episode costs)
cost_estimate: episodes   # episodes: mean cost of the last episode_cost_window collected episodes (one-step
                          #   episodes: the observed constraint value) | critic: batch mean of the twin-max Q_c
episode_cost_window: 256
lagrange_init: 0.0
lagrange_updater: projected  # projected (eq. 16: lambda += sigma (J_c - C_bar), clamped) | gradient (Adam) | pid
lagrange_lr: 0.1          # sigma; with c_bar 0.01 a safe policy unwinds lambda by 0.001 per update
lagrange_max: 5.0         # upper clamp (anti-windup): back to 0 within 5000 updates once safe
