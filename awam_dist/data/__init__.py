"""Data: micro-batch sources and the heterogeneous human/robot sampler."""
