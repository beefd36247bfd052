"""Build human (action-free) shards from a human-video data set on a local path.

    awam-build-human --source {epic_visor,ego4d_fho,hoi4d,h2o,meccano,generic} --root DIR --out DIR \
        --vae DIR --text-encoder DIR [--tokenizer DIR] [--config configs/stage1_paper.yaml] [--part i/n]
    awam-build-human --source generic --toy --root DIR --out DIR    # toy shapes, tiny random encoders

Reads each clip with its source's reader (awam_dist/data/sources/<source>.py: the layout it reads and what it
takes as the interaction region are in that module's docstring), one clip at a time, and writes, through the
shared loop of awam_dist/data/build.py (resumable: a rerun skips finished units; ``--part i/n`` splits the work)::

    OUT/human/<source>-<unit>.tar     ``--clips-per-shard`` clips per unit, ``--clips-per-episode`` windows each
    OUT/build.json, reports/, report.json (clip filters per reason, and ``shake_from``: how many clips' shake
    filter read the camera's poses or IMU and how many estimated it from the frames), encoders/ (tiny ones)

The shards are ``kind: human`` sources for the sampler (configs/stage1_paper.yaml names the five). A clip that
cannot be read stops the build with the file and key named; nothing is skipped silently.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path

from awam_dist.config import load_config
from awam_dist.data.build import (Unit, add_encoder_arguments, build, check_real_build, check_settings,
                                  finish_encoder_arguments, frozen_encoders, shape_settings)
from awam_dist.data.clips import ClipMaker, spread_currents

REPO = Path(__file__).resolve().parents[1]
SOURCES = ("epic_visor", "ego4d_fho", "hoi4d", "h2o", "meccano", "generic")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--source", choices=SOURCES, required=True)
    parser.add_argument("--root", type=Path, required=True, help="the data set's directory, as downloaded")
    parser.add_argument("--out", type=Path, required=True, help="output data set directory")
    parser.add_argument("--toy", action="store_true", help="allow tiny random encoders and toy shapes (tests, demos)")
    parser.add_argument("--config", type=Path, help="run config whose model and data.targets the shards are built for "
                        "(default configs/stage1_paper.yaml; with --toy configs/stage1_toy.yaml)")
    parser.add_argument("--clips-per-episode", type=int, default=3, help="windows per source clip")
    parser.add_argument("--clips-per-shard", type=int, default=8, help="source clips per unit (one shard each)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the tiny random encoders")
    parser.add_argument("--check", action="store_true", help="read the annotations, print the plan; build nothing")
    add_encoder_arguments(parser)
    args = parser.parse_args(argv)
    if args.clips_per_episode < 1 or args.clips_per_shard < 1:
        parser.error("--clips-per-episode and --clips-per-shard must be at least 1")
    if not args.root.is_dir():
        parser.error(f"--root {args.root} is not a directory")
    finish_encoder_arguments(parser, args, REPO / "configs")
    return args


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    cfg = load_config(args.config)
    model = cfg.model
    check_real_build(args, model)
    reader = importlib.import_module(f"awam_dist.data.sources.{args.source}")
    clips = reader.clips(args.root)  # the annotations, read before any encoder or frame (AnnotationFormatError)
    per = args.clips_per_shard
    if args.check:
        plan = [(f"{args.source} at {args.root}: {len(clips)} clips, {args.clips_per_episode} windows each, "
                 f"{(len(clips) + per - 1) // per} shards of up to {per} clips -> {args.out / 'human'}"),
                f"frames at {model.image_height} x {model.image_width}; the first clips:",
                *[f"  {clip}" for clip in clips[:5]],
                *([f"  ... {len(clips) - 5} more"] if len(clips) > 5 else [])]
        print("\n".join(plan))
        return {"plan": plan}
    settings = {"builder": "human", "source": args.source, "root": str(args.root.resolve()), "clips": len(clips),
                "clips_per_episode": args.clips_per_episode, "clips_per_shard": args.clips_per_shard,
                "seed": args.seed, "vae": args.vae, "text_encoder": args.text_encoder, "tokenizer": args.tokenizer,
                **shape_settings(cfg)}
    check_settings(args.out, settings, args.force)
    encoders = frozen_encoders(args.out, model, args.seed, args.vae, args.text_encoder, args.tokenizer, args.device)
    maker = ClipMaker(model, encoders, cfg.data.targets,
                      invalid_affordance=cfg.data.invalid_affordance)
    units = [Unit(args.source, i, tuple(clips[i * per:(i + 1) * per])) for i in range((len(clips) + per - 1) // per)]
    size = (model.image_height, model.image_width)

    def unit_episodes(unit: Unit):
        for clip in unit.work:
            episode = reader.episode(args.root, clip, size)
            yield episode, spread_currents(len(episode.frames), model, args.clips_per_episode)

    report = build(args.out, units, unit_episodes, maker, settings, desc=f"human {args.source}", part=args.part)
    print(json.dumps(report), file=sys.stderr)
    return report


if __name__ == "__main__":
    from tools.cli import build_human

    raise SystemExit(build_human())
