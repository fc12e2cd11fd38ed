lr: 0.001
batch_size: 256
utd_ratio: 1.0
