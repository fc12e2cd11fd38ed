# Plain SAC for comparison: the same loss module with lambda frozen at 0
defaults:
  - ssac
  - _self_
name: sac
safe: false
