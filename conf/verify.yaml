# python recipes/verify.py report=docs/results/ieee39 dataset=data/datasets/ieee39_test2000_opt n_snapshots=200
report: docs/results/ieee39                # a report folder: report.json and policies/*.pt (recipes/evaluate.py)
dataset: data/datasets/ieee39_test2000_opt # a make_dataset folder whose test split (with oracle labels) is replayed
out: ${report}/time_domain
n_snapshots: 200                           # the first n test snapshots
n_workers: 2                               # processes (one ANDES replay is single-threaded)
step_check: true                           # also replay the ensemble's decision with the setpoints stepped at once
replay: {}                                 # timings overriding the dynamics overlay: t_end_s, decision_delay_s, ramp_s
hydra:
  run:
    dir: outputs/verify/${now:%Y-%m-%d_%H-%M-%S}   # Hydra's job log; the report goes to `out`
