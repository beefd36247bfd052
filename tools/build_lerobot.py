"""Build robot shards from a LeRobot-format data set on a local path (v2.0, v2.1 or v3.0).

    awam-build-lerobot --root DIR --out DIR --vae DIR --text-encoder DIR [--tokenizer DIR]
        [--config configs/stage1_paper.yaml] [--camera NAME] [--fps 10] [--clips-per-episode 3]
        [--episodes-per-shard 4] [--dataset NAME] [--embodiment NAME] [--fit stretch|crop]
        [--state-key observation.state] [--action-key action] [--state LAYOUT] [--action LAYOUT]
        [--affordance FEATURE] [--device cuda] [--part i/n]
        [--check] [--force]
    awam-build-lerobot --toy --root DIR --out DIR      # toy shapes (configs/stage1_toy.yaml), tiny random encoders

Without ``--toy`` the builder needs real encoders and a config with real shapes (default
configs/stage1_paper.yaml) and stops with an error saying what to pass otherwise; ``--toy``
switches the default config to configs/stage1_toy.yaml and allows tiny random encoders (seed
``--seed``). ``--part i/n`` builds every n-th unit (data/build.py): n such runs give one build's files.

**Layouts.** ``--state`` and ``--action`` choose and convert the source's dimensions into the model's vectors
(names from info.json, indices, ``A:B`` slices, ``euler(...)``, ``quat(...)``, ``gripper(ITEM,CLOSED,OPEN)``;
awam_dist/data/layout.py), e.g. ``--state x,y,z,euler(qx,qy,qz,qw),gripper`` for an 8-D state with a quaternion,
or ``--state 0:7`` for the first arm of a two-arm set. Without them, the ``--config``'s ``data.sources`` entry named
like the data set (``--dataset``) gives them (its ``layout: {state: ..., action: ...}``), so a run config can state
every source's layout. What the layout leaves is padding: no action loss there,
zero state; the layout travels in meta.json and stats.json, and a policy built from the data answers in the
source's own layout.

**Checked first.** Before any encoder is built or frame read, what ``meta/info.json`` declares is checked
against the build (the version, fps, feature specs, camera, state/action/interaction-point features and
their widths against the model's): every problem is one line, and the console script prints them
without a traceback. ``--check`` does only this and prints the plan (camera and frame size, frame step,
the state/action mapping into the model's vectors, clips per episode and shards). ``--force`` starts over
in ``--out``; a build that finished no unit never blocks a corrected rerun (data/build.py).

Reads the episodes with :mod:`awam_dist.data.sources.lerobot` (camera, resizing, fps resampling,
padding and instruction choices are described there), picks ``--clips-per-episode`` current
frames spread over each episode (:func:`awam_dist.data.clips.spread_currents`) and writes, via
the shared loop of :mod:`awam_dist.data.build`::

    OUT/robot/<dataset>-<unit>.tar   one shard per ``--episodes-per-shard`` episodes (index order)
    OUT/stats.json                   action/state mean and std of data set ``--dataset``
    OUT/build.json, reports/, report.json, encoders/ (tiny random encoders without --vae)

The clips carry no afd/heat (LeRobot has no affordance annotations): train on them with
``data.affordance_optional: true`` and ``has_affordance: false`` (Stage II), unless ``--affordance`` names
a per-frame interaction-point feature (``(x, y, visible)`` per point in the camera's source pixels, the
module docstring of awam_dist/data/sources/lerobot.py): a simulator's export writes it from object state
(RoboCasa, CALVIN), and the clips then get afd/heat fields and ``afd_valid`` like MetaWorld's (clips with
no visible point in any future frame are filtered or masked, ``data.invalid_affordance``). A rerun with the same command skips finished
units; one with other settings is refused. Episodes shorter than one clip (13 frames after
resampling: the history before an episode's start repeats frame 0) give no samples and are counted in the report's episodes only.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from awam_dist.config import load_config
from awam_dist.data.build import (BuildRefused, Unit, add_encoder_arguments, build, check_real_build, check_settings,
                                  finish_encoder_arguments, frozen_encoders, shape_settings)
from awam_dist.data.clips import ClipMaker, spread_currents
from awam_dist.data.sources.lerobot import (FITS, LeRobotDataset, build_plan, check_dataset, episodes, frame_step,
                                            safe_name)

REPO = Path(__file__).resolve().parents[1]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, required=True, help="LeRobot data set directory (holds meta/info.json)")
    parser.add_argument("--out", type=Path, required=True, help="output data set directory")
    parser.add_argument("--toy", action="store_true", help="allow tiny random encoders and toy shapes (tests, demos)")
    parser.add_argument("--config", type=Path, help="run config whose model (frame size, dims) and data.targets the "
                        "shards are built for (default configs/stage1_paper.yaml; with --toy configs/stage1_toy.yaml)")
    parser.add_argument("--camera", help="camera feature key or name, video or image (default: the first camera)")
    parser.add_argument("--fps", type=float, default=10.0, help="target frame rate (every round(src/fps)-th frame)")
    parser.add_argument("--clips-per-episode", type=int, default=3)
    parser.add_argument("--episodes-per-shard", type=int, default=4)
    parser.add_argument("--dataset", help="data set name in meta.json and stats.json (default: the root's name)")
    parser.add_argument("--embodiment", help="default: info.json's robot_type, else 'unknown'")
    parser.add_argument("--seed", type=int, default=0, help="seed of the tiny random encoders")
    parser.add_argument("--fit", choices=FITS, default="stretch", help="resize the whole frame or a centred crop")
    parser.add_argument("--state-key", default="observation.state")
    parser.add_argument("--action-key", default="action")
    parser.add_argument("--state", metavar="LAYOUT", help="the state's layout: names, indices or A:B slices, with "
                        "euler(...)/quat(...)/gripper(ITEM,CLOSED,OPEN), in model order (awam_dist/data/layout.py; "
                        "default: the identity, zero-padded)")
    parser.add_argument("--action", metavar="LAYOUT", help="the action's layout, as --state, and delta(ITEM,STATE): "
                        "absolute targets relative to the state at each clip's current frame (openpi's delta actions)")
    parser.add_argument("--affordance", metavar="FEATURE", help="per-frame interaction points (x, y, visible) "
                        "in source pixels, e.g. written by a simulator from object state (default: no afd/heat)")
    parser.add_argument("--check", action="store_true", help="check the metadata and print the plan; build nothing")
    add_encoder_arguments(parser)
    args = parser.parse_args(argv)
    if args.clips_per_episode < 1 or args.episodes_per_shard < 1:
        parser.error("--clips-per-episode and --episodes-per-shard must be at least 1")
    if not args.fps > 0:
        parser.error("--fps must be positive")
    finish_encoder_arguments(parser, args, REPO / "configs")
    return args


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    cfg = load_config(args.config)
    model = cfg.model
    check_real_build(args, model)
    data = LeRobotDataset(args.root)
    dataset = args.dataset or data.root.resolve().name
    declared = next((dict(s.layout) for s in cfg.data.sources if s.name == dataset), {})
    args.state, args.action = args.state or declared.get("state"), args.action or declared.get("action")
    problems = check_dataset(data, model, args.camera, args.state_key, args.action_key, args.affordance, args.state,
                             args.action)
    if problems:
        raise BuildRefused([f"{args.root}: {p}" for p in problems])
    if args.check:
        plan = build_plan(data, model, args.camera, args.fps, args.fit, args.state_key, args.action_key,
                          args.affordance, args.clips_per_episode, args.episodes_per_shard, args.state, args.action)
        print("\n".join(plan))
        return {"plan": plan}
    camera = data.camera_key(args.camera)
    embodiment = args.embodiment or data.robot_type or "unknown"
    indices = data.episode_indices()
    settings = {
        "builder": "lerobot", "root": str(data.root.resolve()), "codebase_version": data.version,
        "episodes": len(indices), "camera": camera, "fps": args.fps, "frame_step": frame_step(data.fps, args.fps),
        "clips_per_episode": args.clips_per_episode, "episodes_per_shard": args.episodes_per_shard,
        "dataset": dataset, "embodiment": embodiment, "seed": args.seed, "fit": args.fit,
        "state_key": args.state_key, "action_key": args.action_key,
        **({"state_layout": args.state} if args.state else {}),
        **({"action_layout": args.action} if args.action else {}),
        **({"affordance_key": args.affordance} if args.affordance else {}),
        "vae": args.vae, "text_encoder": args.text_encoder, "tokenizer": args.tokenizer, **shape_settings(cfg),
    }
    out = args.out
    check_settings(out, settings, args.force)
    encoders = frozen_encoders(out, model, args.seed, args.vae, args.text_encoder, args.tokenizer, args.device)
    maker = ClipMaker(model, encoders, cfg.data.targets,
                      invalid_affordance=cfg.data.invalid_affordance)
    per = args.episodes_per_shard
    units = [Unit(safe_name(dataset), i, tuple(indices[i * per:(i + 1) * per]))
             for i in range((len(indices) + per - 1) // per)]

    def unit_episodes(unit: Unit):
        for episode in episodes(data, model, camera, args.fps, dataset, embodiment, indices=unit.work,
                                fit=args.fit, state_key=args.state_key, action_key=args.action_key,
                                affordance_key=args.affordance, state=args.state, action=args.action):
            yield episode, spread_currents(len(episode.frames), model, args.clips_per_episode)

    report = build(out, units, unit_episodes, maker, settings, desc=f"lerobot {dataset}", part=args.part)
    print(json.dumps(report), file=sys.stderr)
    return report


if __name__ == "__main__":
    from tools.cli import build_lerobot

    raise SystemExit(build_lerobot())
