# After the last collection, deterministic actor updates without the entropy term (beyond the paper;
# gridrl.training.greedy.greedy_improvement), in validated rounds.
objective: critics    # critics: the reward critics' value | dc: the DC model's loss change / E2 and a penalty on
                      #   loadings and |delta f| above their margins stand in for the reward critics (raw
                      #   observations; gridrl.envs.features.DCObjective) | critics_dc: both. SSAC's cost critic
                      #   weighs in by cost_weight
updates: 1000         # actor updates in all
lr: 1.0e-4
checks: 4             # in this many rounds, each kept only if it solves as many validation snapshots at lower losses
validation: 1000      # snapshots of the training distribution, drawn with their own seed, that each round is checked on
confirm: 0            # > 0: the kept round must also solve as large a share of this many more snapshots (their own
                      #   seed) as of the validation ones and as the start, else the next-ranked round is checked;
                      #   when none is, the checked round that solves the most is kept if it beats the start
                      #   (0: no confirmation)
confirm_checks: 0     # confirm > 0: at most this many ranked rounds are checked (0: all)
cost_weight: 1.0      # SSAC: weight of the cost critic (plain SAC: 0, its own objective)
retries: 3            # SSAC: a round that solves fewer is taken again with 4x the cost weight, this many times
patience: 0           # without retries (cost_weight 0, plain SAC): rounds in a row that may solve fewer, the course
                      #   going on from them, before the step ends (never kept; 0: the first one ends it)
dc_margin: 0.95       # dc, critics_dc: x each monitored element's limit
dc_freq_margin: 0.8   # dc, critics_dc: x env.freq_tolerance_hz (null: no frequency term)
dc_penalty: 100.0     # dc, critics_dc: weight of the loading and frequency penalty
starts_every: 0       # > 0: the evaluated actor is also kept at every this-many-th periodic evaluation, and the step
                      #   starts from the kept or final actor that solves the most validation snapshots, then at the
                      #   lowest losses (0: from the final actor)
