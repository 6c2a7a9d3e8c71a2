"""Training PoseNet and DefNet (paper Sec. 4): config, schedule, samples, objectives,
checkpoints, validation and the loop (docs/training.md)."""
