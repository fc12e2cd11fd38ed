# SSAC's default exploration: the DC screen
defaults:
  - dc
