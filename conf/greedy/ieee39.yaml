# ieee39's default greedy step: on the DC model (greedy=none turns it off)
defaults:
  - dc
