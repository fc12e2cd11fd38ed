# python recipes/make_dataset.py grid=ieee39 n_snapshots=120000 test_size=20000 seed=0
defaults:
  - grid: ieee39
  - _self_

n_snapshots: 1200
test_size: 200
seed: 0
chunk_size: 256
n_workers: 1
oracle: true
store_states: null        # null: store post-disturbance states for grids <= 500 buses
freq_tolerance_hz: 0.02
out_dir: ${hydra:runtime.cwd}/data/datasets/${grid.name}_n${n_snapshots}_s${seed}

hydra:
  searchpath:             # the bundled grid overlays ship inside the package
    - pkg://gridrl.conf
  run:
    dir: outputs/make_dataset/${grid.name}/${now:%Y-%m-%d_%H-%M-%S}
