lr: 0.001
lr_end: 0.0001            # linear decay of the networks' learning rate over the run (null: constant)
batch_size: 256
utd_ratio: 0.5            # gradient updates per collected env step
