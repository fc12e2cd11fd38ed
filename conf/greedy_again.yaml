# python recipes/greedy.py run=runs/c4661/ssac/seed18 out=runs/c4661/ssac_greedy/seed18 greedy=case4661
defaults:
  - greedy: ???           # the greedy settings to take the step with (conf/greedy/), e.g. the grid's; greedy.<key>= on top
  - _self_
run: ???                  # a finished run folder (its checkpoint.pt and policy_before_greedy.pt)
out: ???                  # the new run folder: policy.pt, result.json, eval_per_snapshot.npz and the run's record
hydra:
  run:
    dir: outputs/greedy/${now:%Y-%m-%d_%H-%M-%S}   # Hydra's job log; the run goes to `out`
