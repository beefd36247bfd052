"""awam_dist: distributed training of AffordanceWAM, an affordance-aware World Action Model."""

__version__ = "0.1.0"
