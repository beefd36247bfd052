"""Distributed engine: process group and mesh, FSDP2 parallelisation, checkpoints, DeepSpeed."""
