every_frames: 500         # the paper: one evaluation every 500 env steps
n_snapshots: 200          # held-out snapshots per periodic evaluation (the final one uses all)
