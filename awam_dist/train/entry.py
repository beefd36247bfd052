"""The shared command line of launch/stage1.py and launch/stage2.py.

    accelerate launch [--config_file configs/accelerate/X.yaml] launch/stage1.py --config FILE [--config LAYER ...] \
        [key=value ...]

Parses the config (errors are printed and exit with status 2 before any process group
exists), sets up the process group and mesh, trains, and ends every rank through
``env.finish`` (docs/design.md#the-gloo-exit-crash).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys

from awam_dist.config import ConfigError, load_config
from awam_dist.distributed import env as dist_env


def main(argv: list[str] | None = None, description: str = "Train AffordanceWAM", stage: str = "stage1") -> None:
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--config", required=True, action="append",
                        help="YAML config (may list others under defaults:); repeat to layer files, e.g. an ablation")
    parser.add_argument("overrides", nargs="*", help="dotted.key=value overrides, e.g. train.steps=100")
    args = parser.parse_args(argv)
    try:
        cfg = load_config(args.config, args.overrides)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    if cfg.schedule.stage != stage:
        print(f"error: {' + '.join(args.config)} is a {cfg.schedule.stage} config (schedule.stage); this entry point "
              f"runs {stage}: use launch/{cfg.schedule.stage}.py", file=sys.stderr)
        sys.exit(2)

    rank = os.environ.get("RANK", "0")
    logging.basicConfig(level=logging.INFO if rank == "0" else logging.WARNING,
                        format=f"%(asctime)s [rank {rank}] %(levelname)s %(name)s: %(message)s")
    try:
        env = dist_env.setup(cfg.dist)
    except ConfigError as exc:  # checked before the process group exists
        print(f"error: {exc}", file=sys.stderr)
        dist_env.finish(2)
    from awam_dist.train.trainer import train

    status = 0
    try:
        state = train(cfg, env)
        if env.is_main:
            print(f"done: {state.step} steps, {state.skipped_steps} skipped; run directory {cfg.run.dir}", flush=True)
    except Exception:
        logging.getLogger("awam_dist").exception("training failed on rank %d", env.rank)
        status = 1
    dist_env.finish(status)
