backend: single           # single | multisync (collector=multisync) | ray (collector=ray)
frames_per_batch: 64
total_frames: 40000      # env steps collected in all (the grid presets set their own)
init_random_frames: 1024     # a multiple of frames_per_batch (the collector rounds up anyway)
num_workers: 1            # env workers (multisync, ray); the single collector has one
