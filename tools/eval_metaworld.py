"""Closed-loop evaluation on MetaWorld through the policy client, beside the scripted experts on the same episodes.

    python tools/eval_metaworld.py --checkpoint runs/demo/stage2 --tasks reach-v3,button-press-v3 --episodes 5 \
        --out eval.json [--execute 4] [--max-frames 60] [--seed 1000]
    python tools/eval_metaworld.py --server ws://127.0.0.1:8765 --tasks reach-v3 --episodes 5 --out eval.json

Without ``--server`` it loads ``--checkpoint`` (a bundle, run or checkpoint directory, or an export) and starts a
policy server on loopback in this process (the same server as ``tools/serve_policy.py``); with ``--server URL`` it
drives a policy that ``tools/serve_policy.py`` (or any server speaking openpi's protocol and sending
``frames_shape`` in its metadata) serves elsewhere, and needs no checkpoint: the frame size and the number of
observed frames come from the server's metadata, and the sampler is the server's (sampler options here are
refused). The episodes, the control and the scores are awam_dist/eval/metaworld_loop.py's: per task and episode
i, the placement and reset seed come from ``episode_seeds(--seed, task, i, --split)`` (the default seed 1000
differs from the builders' 0). ``--split dev`` (the default) is where settings are chosen; ``--split test``
reports them, once per reported number. Neither split shares a placement with the data set's training or
held-out episodes, and an episode on a placement its training shards hold is refused. Control follows the data set's recording as its builder wrote it in ``build.json`` (``--data
DIR``; default: the directory of the checkpoint config's ``data.stats``, found upward; without one, the
recorder's defaults, with a warning). Writes per-task and overall success rates (with 95% Wilson intervals) and
mean closest approach, every episode, seeds and settings as JSON, and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "osmesa")

from awam_dist.data.sources.metaworld import task_spec  # noqa: E402
from awam_dist.eval.metaworld_loop import EVAL_SPLITS, OVERFIT_SPLIT, evaluate_client, find_build  # noqa: E402
from awam_dist.eval.report import episodes_table  # noqa: E402
from awam_dist.infer.client import PolicyClient  # noqa: E402
from awam_dist.infer.sampler import add_sampler_arguments, sampler_overrides  # noqa: E402


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", help="bundle, run or checkpoint directory, or export (not with --server)")
    p.add_argument("--tasks", default="reach-v3", help="comma-separated MetaWorld v3 tasks")
    p.add_argument("--episodes", type=int, default=5, help="episodes per task")
    p.add_argument("--out", required=True, type=Path, help="JSON report")
    p.add_argument("--seed", type=int, default=1000, help="placement and reset seeds of the episodes")
    p.add_argument("--first-episode", type=int, default=0, help="index of the first episode of each task (episodes "
                   "FIRST to FIRST + EPISODES - 1: 25 gives 25 test placements that episodes 0-24 never hold)")
    p.add_argument("--split", choices=(*EVAL_SPLITS, OVERFIT_SPLIT), default="dev",
                   help="dev: choose settings here; test: report, once per number; train: the overfit check, which "
                   "replays the training placements (with the builder's --seed)")
    p.add_argument("--server", help="an already running policy server's URL (default: start one here)")
    p.add_argument("--data", type=Path, help="the training data set (its build.json fixes steps per frame and camera; "
                   "default: found from the checkpoint's data.stats)")
    p.add_argument("--encoders", help="the frozen encoders the training data was built with (default: found)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--execute", type=int, default=4, help="actions of each chunk executed before asking again")
    p.add_argument("--max-frames", type=int, default=60, help="frames (of 4 simulator steps) per episode")
    add_sampler_arguments(p)
    args = p.parse_args(argv)
    if (args.server is None) == (args.checkpoint is None):
        p.error("give either --checkpoint (a policy served in this process) or --server URL")
    if args.server and sampler_overrides(args):
        p.error("sampler options apply where the policy runs: pass them to serve_policy.py, not with --server")
    return args


def main(argv=None) -> dict:
    args = parse(argv)
    tasks = [t for t in args.tasks.split(",") if t]
    for task in tasks:
        task_spec(task)
    server = None
    build = find_build(args.data) if args.data else None
    if args.data and build is None:
        raise SystemExit(f"error: no build.json in {args.data} or above")
    if args.server:
        url = args.server
    else:
        from awam_dist.infer.policy import load_policy
        from awam_dist.infer.server import PolicyServer, policy_handler

        policy = load_policy(args.checkpoint, args.encoders, args.device)
        policy.sampler = replace(policy.sampler, **sampler_overrides(args))
        policy.sampler.check()
        if build is None and policy.cfg.data.stats:
            build = find_build(Path(policy.cfg.data.stats[0]).parent)
        server = PolicyServer(policy_handler(policy), port=0, metadata=policy.metadata())
        server.start()
        url = f"ws://127.0.0.1:{server.port}"
    try:
        with PolicyClient(url) as client:
            report = evaluate_client(client, url, tasks, args.episodes, args.seed, args.execute, args.max_frames,
                                     build, args.split, args.first_episode)
    finally:
        if server is not None:
            server.stop()
    report = {"checkpoint": args.checkpoint and str(args.checkpoint), "server": args.server, **report}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1))
    print(episodes_table(report))
    print(f"wrote {args.out} ({report['seconds']} s)")
    return report


if __name__ == "__main__":
    main()
