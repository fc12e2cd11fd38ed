# case4661's default greedy step: on the DC model (greedy=none turns it off), with wider margins than activsg2000's
# (at 0.95 x the limits a round that kept every validation snapshot overflowed 3 of 1,000 test snapshots), in 60
# short rounds that go on through every round even when rounds in a row lose validation snapshots (those are never
# kept), the kept round checked once more on 2,000 confirmation snapshots (at most 10 rounds checked), and without
# the cost critic (weighed in at 4-64 it lost 0.2-26 % of the validation snapshots)
defaults:
  - dc
  - _self_
updates: 6000
checks: 60
validation: 1000
confirm: 2000          # the kept round must also solve as large a share of 2,000 more snapshots
confirm_checks: 10     # about 30 s each
cost_weight: 0.0
patience: 60           # rounds in a row that may solve fewer validation snapshots before the course ends
dc_margin: 0.9
starts_every: 5        # the step starts from the best of the actors kept every 5 evaluations and the final one
dc_freq_margin: 0.8
