lr: 0.001
batch_size: 256
utd_ratio: 0.25           # gradient updates per collected env step
