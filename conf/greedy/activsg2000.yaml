# activsg2000's default: no greedy step (the DC model reads raw observations, this preset learns on projected ones)
defaults:
  - none
