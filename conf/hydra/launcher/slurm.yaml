# python recipes/train.py -m hydra/launcher=slurm seed=8,10,18,22,28 [hydra.launcher.partition=cpu]
# One SLURM job per run (hydra-submitit-launcher's submitit_slurm, extra "distributed"). The run folders are the
# same as on one machine (hydra.sweep.dir, on a file system that every node mounts at the same path); a job that
# hits its time limit or is preempted is requeued (max_num_timeout times) and resumes from its checkpoint.pt.
defaults:
  - submitit_slurm

timeout_min: 120          # per job; ieee39's 30k env steps take about 10 min on one loaded core
cpus_per_task: 1          # the env's power flows and torch (torch_threads) share one core
mem_gb: 4
tasks_per_node: 1
nodes: 1
max_num_timeout: 3        # requeues after a timeout or preemption; each resumes from the run's checkpoint.pt
partition: null           # your cluster's partition (and account, qos, ...: see hydra-submitit-launcher)
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
