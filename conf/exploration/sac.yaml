# plain SAC's default exploration: the paper's (exploration=dc screens it as SSAC's)
defaults:
  - none
