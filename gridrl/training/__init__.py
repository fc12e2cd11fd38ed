"""Layer 6: training runs: builders, config validation, checkpoints, the training loop and its parts (setup,
learner, run state, exploration, greedy step, behaviour cloning), evaluation."""
