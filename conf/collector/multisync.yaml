# python recipes/train.py collector=multisync collector.num_workers=2
# TorchRL MultiSyncCollector: num_workers env processes on this machine, each with its own power-flow
# problem and snapshot stream (seeded per worker); every batch holds frames_per_batch frames from all of them.
defaults:
  - default
  - _self_

backend: multisync
num_workers: 2            # frames_per_batch must be a multiple of num_workers x env.batch_size
