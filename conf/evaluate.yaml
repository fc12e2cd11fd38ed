# python recipes/evaluate.py runs=[multirun/train/ieee39/ssac,multirun/train/ieee39/sac] out=docs/results/ieee39
runs: ???                 # run folders (holding policy.pt) or Hydra multirun folders
out: reports/${now:%Y-%m-%d_%H-%M-%S}
ensemble: true            # add the validated ensemble of every safe agent (oracle fallback)
ensemble_validation: all  # all: every proposal AC-validated | ranked: the best DC-estimated proposal first, the rest if it fails
ensemble_fallback: oracle # where no proposal passes: oracle (then the benchmark) | oracle_optimum (the AC optimum between) | benchmark
max_snapshots: null       # null: the whole test split
dataset: null             # a make_dataset folder whose test split (with oracle / optimum labels) is used instead
policy_dtype: float32     # float16: save (and evaluate) the policies with float16 weights (large grids)
save_policies: true       # false: a second split's report, whose policies are the first report's
figures: true             # false: tables only, no Figs. 4-7 or training curves (a second split's report)
torch_threads: 1          # decision times are reported for one thread, as in training
pf_threads: 1             # OS threads of the power flows that evaluate the agents on the test split (2: both cores
                          #   of a 2-core machine on a large grid; the ensemble's decisions keep their own threads)
# +grid=<name> (and its overrides, e.g. ++grid.out_of_service.gens=[29] ++grid.out_of_service.keep_plants=true):
#   a changed grid of the agents' layout to decide on, whose test split `dataset` holds (the drift study's unit_out)
hydra:
  searchpath:             # the bundled grid overlays ship inside the package
    - pkg://gridrl.conf
  run:
    dir: outputs/evaluate/${now:%Y-%m-%d_%H-%M-%S}   # Hydra's job log; the report goes to `out`
