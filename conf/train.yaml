# python recipes/train.py                      (ieee39, SSAC, prints the evaluation table)
# python recipes/train.py -m seed=8,10,18,22,28 (the paper's five seeds)
defaults:
  - grid: ieee39
  - algo: ssac
  - optional exploration: ${algo}  # conf/exploration/<algo>.yaml: SSAC's DC screen, SAC's none; exploration=dc|none
  - optional greedy: ${grid}       # conf/greedy/<grid>.yaml (none where there is none); greedy=none|critics|dc|critics_dc
  - env: default
  - collector: default
  - buffer: default
  - optim: default
  - eval: default
  - _self_
  - optional preset: ${grid}   # conf/preset/<grid>.yaml: networks, budget and test split suited to the grid

seed: 8
network_hidden: [128, 128]  # hidden layers of every network (algo=ssac); the grid presets widen them
torch_threads: 1           # torch's intra-op threads (the env's power flows run on their own threads)
progress: true
time_budget_s: 0          # > 0: stop collecting after this many seconds (checked at evaluations)
dataset:
  path: null              # a dataset from recipes/make_dataset.py; null: generate the test split here
  train_from_dataset: true
  n_test: 1000
  seed: 12345             # the held-out snapshots' seed (training samples use the run's seed)
  oracle: true
  oracle_preset: near_optimal  # the test split's oracle labels (the deployed fallback is the fast preset)
  optimum: false          # label the test split with the AC-OPF optimum too (the report's reference)
  n_workers: 1
  cache_dir: ${hydra:runtime.cwd}/data/datasets
checkpoint:
  save_buffer: true
init_from: null           # beyond the paper: a policy file, run folder or report folder whose agent starts the actor
                          #   (fine-tuning on a changed grid; gridrl.training.init_from)
init_critic_warmup_updates: 1000  # with init_from: the first updates train the (fresh) critics only
bc:                       # beyond the paper: a behaviour-cloning warm start of the actor (runs named <algo>_bc);
                          #   its runs collect with the cloned policy from the first step (no random warm-up)
  dataset: null           # a dataset whose train split has oracle labels (make_dataset.py ... oracle_train=true)
  epochs: 30              # passes of Adam over its feasible labels before the first env step
  batch_size: 256
  lr: 1.0e-3
  critic_warmup_updates: 1000  # the first updates train the critics only, on the cloned policy's experience
  weight: 100.0           # then every actor update adds weight x the squared distance of its actions to a batch
                          #   of the labels (TD3+BC's term; 0: the warm start alone)

hydra:
  searchpath:             # the bundled grid overlays ship inside the package
    - pkg://gridrl.conf
  run:
    dir: outputs/train/${grid.name}/${algo.name}/seed${seed}
  sweep:
    dir: multirun/train/${grid.name}/${algo.name}
    subdir: seed${seed}
