# case4661's default greedy step: on the DC model (greedy=none turns it off), activsg2000's margins
defaults:
  - activsg2000
  - _self_
