# Both the reward critics and the DC model (see critics.yaml)
defaults:
  - critics
  - _self_
objective: critics_dc
