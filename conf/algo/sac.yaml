# Plain SAC for comparison: the same loss module with lambda frozen at 0
defaults:
  - ssac
  - _self_
name: sac
safe: false
safe_exploration: none  # the paper's exploration (algo.safe_exploration=dc: the DC screen, as SSAC)
