# The DC model's loss change and loading penalty stand in for the reward critics (see critics.yaml)
defaults:
  - critics
  - _self_
objective: dc
