# python recipes/make_dataset.py grid=activsg2000 n_snapshots=140000 test_size=20000 n_workers=2 seed=0
# python recipes/make_dataset.py executor=ray n_workers=32 ...   (on the Ray cluster at $RAY_ADDRESS)
# A killed run started again with the same settings continues at the next chunk (finished chunks wait
# in ${out_dir}.work); with other settings it is refused, unless restart=true.
defaults:
  - grid: ieee39
  - _self_

n_snapshots: 1200
test_size: 200
seed: 0
chunk_size: 256
n_workers: 1              # processes; the dataset does not depend on them
n_threads: 1              # power-flow threads per process; nor on them
executor: local           # local (n_workers processes here) | ray (n_workers Ray actors; the same dataset)
ray_address: null         # executor=ray: the cluster (host:port, ray://host:port, auto); null: $RAY_ADDRESS, else a
                          # local Ray cluster started for the run
oracle: true              # label the test split with the re-dispatch oracle
oracle_preset: fast       # fast (the oracle's default) or near_optimal (closer to the AC optimum, ~3x the time)
optimum: false            # label the test split with the AC-OPF optimum (gridrl.scenarios.optimum)
oracle_train: false       # give the train split those labels too (the agent needs only the benchmark's)
oracle_test_size: null    # label only the test split's first rows with the oracle (null: every row)
optimum_test_size: null   # the same for the optimum (large grids: its 0.5-2 s per snapshot)
store_states: null        # null: store post-disturbance states for grids <= 500 buses
freq_tolerance_hz: 0.02
restart: false            # discard an unfinished work folder made by other settings instead of refusing it
out_dir: ${hydra:runtime.cwd}/data/datasets/${grid.name}_n${n_snapshots}_s${seed}

hydra:
  searchpath:             # the bundled grid overlays ship inside the package
    - pkg://gridrl.conf
  run:
    dir: outputs/make_dataset/${grid.name}/${now:%Y-%m-%d_%H-%M-%S}
