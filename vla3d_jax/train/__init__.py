"""Training: optimiser and schedule, train state, generic step and loop, checkpoints, logs."""
