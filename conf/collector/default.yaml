frames_per_batch: 64
total_frames: 50000      # about 9 min with 1 core per run (two runs side by side on the 2 cores)
init_random_frames: 1000
num_workers: 1            # > 1: MultiSyncCollector over env processes
