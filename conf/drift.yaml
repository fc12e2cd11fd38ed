# python recipes/drift.py grid=ieee39   (the shipped ieee39 agents on test splits away from their training distribution)
defaults:
  - grid: ieee39
  - _self_

report: docs/results/${grid.name}   # a report folder (recipes/evaluate.py): its agents and validated ensemble
out: ${report}/drift                # one report per split under it, the table (README.md) and the figure
data_dir: data/datasets             # the splits' datasets: <data_dir>/<grid>_drift_<split>, made where missing
n_snapshots: 1000                   # test snapshots per split, each with near-optimal oracle and optimum labels
seed: 4242                          # not the training runs' test seed (12345) nor a training seed
chunk_size: 250
n_workers: 1
ensemble_validation: all            # all | ranked (EnsembleDecider's validation)
ensemble_fallback: oracle_optimum   # oracle | oracle_optimum | benchmark (EnsembleDecider's fallback)
splits:                             # name -> the scenario settings it changes (the overlay's scenario: keys), or
                                    #   gens_out: generator rows (1-based) out of service in every snapshot, their
                                    #   plants kept in the agents' layout ("largest_in_receiving_area": the largest
                                    #   unit of the first infeed's area whose outage leaves a feasible dispatch)
  loads_80_85: {load_scale: [0.8, 0.85]}
  loads_85_90: {load_scale: [0.85, 0.9]}
  loads_110_115: {load_scale: [1.1, 1.15]}
  loads_115_120: {load_scale: [1.15, 1.2]}
  outages: {line_outage_probability: 0.3}
  hvdc_70: {hvdc_scale: 0.7}
  hvdc_120: {hvdc_scale: 1.2}
  unit_out: {gens_out: largest_in_receiving_area}

hydra:
  searchpath:             # the bundled grid overlays ship inside the package
    - pkg://gridrl.conf
  run:
    dir: outputs/drift/${grid.name}/${now:%Y-%m-%d_%H-%M-%S}   # Hydra's job log; the reports go to `out`
