"""AffordanceWAM model: plain PyTorch, no distributed code (parallelisation is applied from outside)."""

from awam_dist.model.awam import AffordanceWAM

__all__ = ["AffordanceWAM"]
