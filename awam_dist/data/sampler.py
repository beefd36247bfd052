"""The heterogeneous sampler's batch-kind schedule: which micro-batches of a step are human or robot.

FSDP2 hangs when ranks disagree about which sharded modules run (docs/design.md#the-spmd-rule), so the
kind of every micro-batch is a pure function of (seed, step, grad_accum, robot_fraction):
there is no rank argument and no state, hence every rank computes the same sequence by
construction. A human micro-batch runs the World-only forward (no Action Expert call), a
robot micro-batch the joint forward, on every rank alike.

The number of robot micro-batches in step s is floor((s + 1) G f) - floor(s G f) for G
micro-batches per step and robot fraction f, so the ratio is exact over any window of steps
(1:1 with G = 2 and f = 0.5 gives one of each per step); their positions within the step
are shuffled by a generator seeded from (seed, step).
"""

from __future__ import annotations

import math
import random

from awam_dist.seeding import stable_seed

HUMAN, ROBOT = "human", "robot"


def batch_kinds(seed: int, step: int, grad_accum: int, robot_fraction: float) -> list[str]:
    """Kinds of the ``grad_accum`` micro-batches of optimiser step ``step`` (0-based)."""
    robots = math.floor((step + 1) * grad_accum * robot_fraction + 1e-9) - math.floor(
        step * grad_accum * robot_fraction + 1e-9)
    kinds = [ROBOT] * robots + [HUMAN] * (grad_accum - robots)
    random.Random(stable_seed("kinds", seed, step)).shuffle(kinds)
    return kinds
