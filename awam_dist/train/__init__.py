"""Training: the loop, the optimiser and schedules, metrics."""
