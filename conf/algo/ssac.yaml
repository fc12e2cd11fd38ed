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
safe_exploration: dc       # dc: every training action is the first of screen_candidates draws with the fewest
                           #   monitored elements DC-predicted above screen_margin x their limit, the random
                           #   warm-up's too (beyond the paper; gridrl.training.exploration)
screen_candidates: 64
screen_margin: 0.93
screen_uniform: 0          # after the warm-up, this many uniform draws behind the actor's, taken where none of
                           #   the actor's is predicted safe (conf/preset/activsg2000.yaml)
screen_teach_loading: 1.03 # each row's first draw predicted to load an element this much is stored unexecuted,
                           #   with the DC-predicted overflow's reward and cost (null: off)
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
greedy_updates: 0         # > 0: after the last collection, this many deterministic actor updates on the final
                          #   critics, without the entropy term (beyond the paper; gridrl.training.loop.greedy_improvement)
greedy_lr: 1.0e-4
greedy_checks: 4          # in this many rounds, each kept only if it solves as many validation snapshots
greedy_validation: 1000   #   (of this many, drawn from the training distribution with their own seed) at lower losses
greedy_cost_weight: 1.0   # SSAC: weight of the cost critic in them (plain SAC: 0, its own objective)
greedy_retries: 3         # SSAC: a round that solves fewer is taken again with 4x the cost weight, this many times
greedy_objective: critics  # critics: the reward critics' value | dc: the DC model's loss change / E2 and a penalty
                           #   on loadings and |delta f| above their margins stand in for the reward critics (raw
                           #   observations; gridrl.envs.features.DCObjective) | critics_dc: both; SSAC's cost
                           #   critic weighs in as above
greedy_dc_margin: 0.95     # x each monitored element's limit
greedy_dc_freq_margin: 0.8 # x env.freq_tolerance_hz (null: no frequency term, as in session 10 at 4103d89)
greedy_dc_penalty: 100.0
