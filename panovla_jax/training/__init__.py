"""Optimizer, parameter freezing, sharding, train state, the pure train step, checkpoints."""
