# ieee39's default: no greedy step
defaults:
  - none
