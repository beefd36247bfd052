"""Worker of tests/test_spmd.py, started on several gloo ranks by torchrun.

Runs the trainer's micro-batch sequence through the FSDP2 engine for a few steps with
forward hooks counting World and Action Expert calls, gathers every rank's kind sequence,
then makes rank 1 disagree once to check the trainer's run-time guard, and writes rank 0's
findings to ``$OUT/spmd.json``.
"""

import json
import os
import sys

import torch
import torch.distributed as dist

from awam_dist.config import load_config
from awam_dist.data.sampler import HUMAN, ROBOT, batch_kinds
from awam_dist.data.synthetic import SyntheticSource
from awam_dist.distributed.engine import FSDP2Engine
from awam_dist.distributed.env import finish, setup
from awam_dist.train.metrics import read_values
from awam_dist.train.step import parts_pending, reduce_terms_on_device, terms_from_values


def main() -> None:
    cfg = load_config(sys.argv[1], ["dist.device=cpu", "data.source=synthetic", "train.micro_batch_size=1",
                                    "train.grad_accum=3"])
    env = setup(cfg.dist)
    engine = FSDP2Engine(cfg, env)
    source = SyntheticSource(cfg, engine.module, env.rank, env.world_size)
    calls = {"world": 0, "action": 0}
    engine.module.world.register_forward_pre_hook(lambda *_: calls.__setitem__("world", calls["world"] + 1))
    engine.module.action.register_forward_pre_hook(lambda *_: calls.__setitem__("action", calls["action"] + 1))
    record = []
    for step in range(6):
        kinds = batch_kinds(cfg.run.seed, step, cfg.train.grad_accum, cfg.data.robot_fraction)
        for micro, kind in enumerate(kinds):
            before = dict(calls)
            batch = source.batch(step, micro, kind, env.device)
            engine.micro_step(batch, 1 / len(kinds), parts_pending(kinds[micro + 1:]), noise=batch.pop("noise"))
            record.append({"step": step, "kind": kind, "world": calls["world"] - before["world"],
                           "action": calls["action"] - before["action"]})
        engine.optimizer_step()
    gathered = [None] * env.world_size
    dist.all_gather_object(gathered, record)
    # The run-time guard: a rank that ran other kinds than the rest makes every rank stop with an error.
    terms = {"loss": torch.ones(()), "loss_rgb": torch.ones(())}
    kinds = [ROBOT, HUMAN] if env.rank == 1 else [HUMAN, ROBOT]
    try:
        sums, counts = reduce_terms_on_device([(kind, terms) for kind in kinds], env, bad_samples=0)
        terms_from_values(read_values([sums])[0], counts, env)  # the trainer's log read, where the guard is checked
        guard = "no error"
    except RuntimeError as exc:
        guard = str(exc)
    guards = [None] * env.world_size
    dist.all_gather_object(guards, guard)
    if env.is_main:
        with open(os.path.join(os.environ["OUT"], "spmd.json"), "w") as f:
            json.dump({"world_size": env.world_size, "records": gathered, "guards": guards}, f)
    finish(0)


if __name__ == "__main__":
    main()
