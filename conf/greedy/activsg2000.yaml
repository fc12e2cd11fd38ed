# activsg2000's default greedy step: on the DC model (greedy=none turns it off), with margins closer to the limits
# than ieee118's (on this grid the DC model's frequency is what binds the loss reduction)
defaults:
  - dc
  - _self_
updates: 3000
checks: 3
validation: 500
dc_margin: 0.98
dc_freq_margin: 0.9
