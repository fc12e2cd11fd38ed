batch_size: 16            # envs stepped together in one threaded power-flow call
max_steps: 1              # the paper's one-shot decision
action_mode: benchmark_residual  # eq. 18, then the proportional benchmark covers what is left of the imbalance
                                # (a zero action is the benchmark) | reserve_share: eq. 18 alone, as printed
freq_tolerance_hz: 0.02
reward:                   # eq. 19-22
  e1: 1.0
  e2: 100.0               # MW of losses per unit of reward
  e3: 10000.0             # MW^2 of squared overflow per unit
  e4: 100.0               # MW of uncovered imbalance per unit
  c_sys: loss_mw          # loss_mw | production_cost_per_h
  variant: strict         # strict (positive branch needs frequency too) | paper (eq. 22 as printed)
  diverged_reward: -10.0
  shed_weight: 10.0       # MW of C_sys per MW of load shed, in both branches (grids with controllable loads)
