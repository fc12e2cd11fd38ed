frames_per_batch: 64
total_frames: 30000
init_random_frames: 1000
num_workers: 1            # > 1: MultiSyncCollector over env processes
