# the paper's preset explores as the paper
defaults:
  - none
