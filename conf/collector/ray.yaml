# python recipes/train.py collector=ray collector.num_workers=4 [collector.ray_address=head:6379]
# TorchRL RayCollector (synchronous): num_workers Ray actors anywhere on the cluster, each stepping its own
# env; the learner, replay buffer and loss stay in this process, and the actors get its weights every batch.
defaults:
  - default
  - _self_

backend: ray
num_workers: 2            # frames_per_batch must be a multiple of num_workers x env.batch_size
cpus_per_worker: 1        # CPUs each actor reserves on the cluster
ray_address: null         # null: $RAY_ADDRESS, else a local Ray cluster started for the run
