"""Worker of tests/test_spmd.py: every gloo rank computes the micro-batch kinds of ``STEPS`` steps from
(seed, step) alone; rank 0 gathers them all and writes ``$OUT/kinds.json``."""

import json
import os
import sys

import torch.distributed as dist

from awam_dist.config import DistConfig
from awam_dist.data.sampler import batch_kinds
from awam_dist.distributed.env import finish, setup


def main() -> None:
    steps, grad_accum, seed = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
    env = setup(DistConfig(device="cpu"))
    kinds = [kind for step in range(steps) for kind in batch_kinds(seed, step, grad_accum, 0.5)]
    gathered = [None] * env.world_size
    dist.all_gather_object(gathered, {"rank": env.rank, "kinds": kinds})
    if env.rank == 0:
        with open(os.path.join(os.environ["OUT"], "kinds.json"), "w") as f:
            json.dump(gathered, f)
    finish(0)


if __name__ == "__main__":
    main()
