lr: 0.001
batch_size: 256
utd_ratio: 1.0
lr_end: null              # the paper: constant
