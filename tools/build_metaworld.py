"""Build the embedded MetaWorld data set: scripted-expert episodes rendered offline, encoded into shards.

    awam-build-metaworld --toy         # data/toy, what configs/stage1_toy.yaml reads
    awam-build-metaworld --toy --out data/mw --episodes 20 --tasks reach-v3,push-v3,pick-place-v3
    awam-build-metaworld --out data/mw --episodes 200 --tasks reach-v3,push-v3 [--part 0/4] \\
        --config configs/stage1_paper.yaml --vae /models/Wan2.2-TI2V-5B-Diffusers/vae \\
        --text-encoder /models/Wan2.2-TI2V-5B-Diffusers/text_encoder \\
        --tokenizer /models/Wan2.2-TI2V-5B-Diffusers/tokenizer --device cuda

Writes ``OUT/robot/<task>-<block>.tar`` (robot clips from ``--robot-camera``: RGB, afd, heat,
text, state, action), ``OUT/human/<task>-<block>.tar`` (action-free clips of the same
episodes from ``--human-camera``), ``OUT/val/{robot,human}/`` (``--val-episodes`` held-out
episodes per task, of the ``val`` placement split: no placement of them is a training one,
awam_dist/data/sources/metaworld.py ``placement``), ``OUT/test/robot/`` (``--test-episodes`` sealed episodes per
robot task, of the ``test`` placement split, one shard each: only the benchmark's ``--split test`` reads them;
adding them to a finished build changes no training or held-out file), ``OUT/stats.json`` and ``OUT/report.json``
(clip counts, filter rejections, fields left empty); see awam_dist/data/build.py for the layout and
awam_dist/data/sources/metaworld.py for what an episode records. Shapes come from the
config's model (``--config``, default configs/stage1_paper.yaml, with ``--toy`` the toy run), the
affordance-target settings from its ``data.targets``. Without ``--toy`` real encoders
(``--vae``/``--text-encoder``) and real shapes are required; with it, tiny random encoders are
made and saved in ``OUT/encoders``. ``--human-only-tasks`` and ``--human-only-episodes`` make human video matter:
tasks, and further training placements of the other tasks, that only human (action-free) clips cover (the
benchmark's human x affordance table, docs/benchmarks.md). ``--part i/n`` builds every n-th unit
(awam_dist/data/build.py). Rerunning the same command skips finished shards; the output
depends only on the arguments (``--device`` aside).
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "osmesa")

from awam_dist.config import load_config  # noqa: E402
from awam_dist.data.build import (Unit, add_encoder_arguments, build, check_real_build, check_settings,  # noqa: E402
                                  finish_encoder_arguments, frozen_encoders, shape_settings)
from awam_dist.data.clips import ClipMaker, spread_currents  # noqa: E402
from awam_dist.data.sampler import ROBOT  # noqa: E402
from awam_dist.data.sources.metaworld import DEFAULT_TASKS, RecordSettings, record_episode, task_spec  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
PLACEMENT_SCHEME = "split-benchmarks-without-replacement"  # build.json: how episodes choose placements
TOY_DATA = REPO / "data" / "toy"
# 4 tasks x 3 episodes (36 robot + 36 human clips before filtering), 1 held-out episode per task; one episode per
# shard, so that the toy configs' data.holdout can keep one episode of each source out of training
TOY_ARGS = ["--out", str(TOY_DATA), "--episodes", "3", "--val-episodes", "1", "--episodes-per-shard", "1"]


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--toy", action="store_true", help=f"the embedded toy data set: {' '.join(TOY_ARGS)}")
    p.add_argument("--out", type=Path, help="data set directory")
    p.add_argument("--episodes", type=int, help="episodes per task")
    p.add_argument("--val-episodes", type=int, default=0, help="held-out episodes per task, written under OUT/val/")
    p.add_argument("--test-episodes", type=int, default=0, help="sealed test episodes per robot task (test placement "
                   "split), robot clips under OUT/test/; not a build setting: they can be added to a finished build")
    p.add_argument("--tasks", default=",".join(DEFAULT_TASKS), help="comma-separated MetaWorld v3 tasks")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--config", type=Path, help="run config whose model fixes the shapes and whose data.targets the "
                   "fields (default configs/stage1_paper.yaml; with --toy configs/stage1_toy.yaml)")
    p.add_argument("--frames", type=int, default=25, help="frames recorded per episode")
    p.add_argument("--steps-per-frame", type=int, default=4, help="simulator steps (80 Hz) per frame")
    p.add_argument("--clips-per-episode", type=int, default=3)
    p.add_argument("--episodes-per-shard", type=int, default=4)
    p.add_argument("--human-only-tasks", default="", help="comma-separated tasks of --tasks whose episodes give "
                   "human (action-free) clips only: tasks no robot clip covers")
    p.add_argument("--human-only-episodes", type=int, default=0, help="per robot task, this many more training "
                   "episodes (further train-split placements) that give human clips only")
    p.add_argument("--robot-camera", default="corner")
    p.add_argument("--human-camera", default="corner3")
    p.add_argument("--frame-encoder", choices=("efficientnet-lite0",), help="with --toy: the frozen ImageNet "
                   "EfficientNet-Lite0 as the video encoder instead of the tiny random VAE, its projection fitted on "
                   "the first training episode of every task (awam_dist/data/frame_encoder.py)")
    p.add_argument("--check", action="store_true", help="print the plan (episodes, placements, shards); build nothing")
    add_encoder_arguments(p)
    argv = list(sys.argv[1:] if argv is None else argv)
    args = p.parse_args(TOY_ARGS + argv if "--toy" in argv else argv)
    if args.out is None or args.episodes is None:
        p.error("give --out and --episodes (or --toy)")
    args.tasks = [t for t in args.tasks.split(",") if t]
    for task in args.tasks:
        task_spec(task)  # unknown task: an error that lists the known ones
    args.human_only_tasks = [t for t in args.human_only_tasks.split(",") if t]
    if set(args.human_only_tasks) - set(args.tasks):
        p.error(f"--human-only-tasks {','.join(args.human_only_tasks)} must be among --tasks {','.join(args.tasks)}")
    if set(args.human_only_tasks) == set(args.tasks):
        p.error("--human-only-tasks leaves no task with robot clips")
    if args.human_only_episodes < 0 or args.test_episodes < 0:
        p.error("--human-only-episodes and --test-episodes must be at least 0")
    if args.episodes < 1 or args.episodes_per_shard < 1:
        p.error("--episodes and --episodes-per-shard must be at least 1")
    finish_encoder_arguments(p, args, REPO / "configs")
    if args.frame_encoder and (args.vae or not args.toy):
        p.error("--frame-encoder replaces the tiny random VAE: it needs --toy and no --vae")
    return args


def settings_of(args: argparse.Namespace, cfg) -> dict:
    """What the data depends on (recorded in OUT/build.json; a rerun must match)."""
    config = args.config.resolve()
    return {"builder": "metaworld", "config": str(config.relative_to(REPO)) if config.is_relative_to(REPO)
            else str(args.config), "episodes": args.episodes, "val_episodes": args.val_episodes, "tasks": args.tasks,
            "seed": args.seed, "frames": args.frames, "steps_per_frame": args.steps_per_frame,
            "clips_per_episode": args.clips_per_episode, "episodes_per_shard": args.episodes_per_shard,
            "robot_camera": args.robot_camera, "human_camera": args.human_camera, "placements": PLACEMENT_SCHEME,
            **({"human_only_tasks": args.human_only_tasks} if args.human_only_tasks else {}),
            **({"human_only_episodes": args.human_only_episodes} if args.human_only_episodes else {}),
            **({"frame_encoder": args.frame_encoder} if args.frame_encoder else {}),
            "vae": args.vae, "text_encoder": args.text_encoder, "tokenizer": args.tokenizer, **shape_settings(cfg)}


def plan_of(args: argparse.Namespace, cfg, units: list[Unit], currents: list[int]) -> list[str]:
    """What a build would record, one line each (``--check``)."""
    robot = [t for t in args.tasks if t not in args.human_only_tasks]
    lines = [(f"{len(args.tasks)} tasks ({', '.join(args.tasks)}), {args.frames} frames per episode at "
              f"{cfg.model.image_height} x {cfg.model.image_width}, clips at frames {currents}"),
             (f"robot ({args.robot_camera}) and human ({args.human_camera}) clips of {args.episodes} train-split "
              f"episodes per task for {', '.join(robot)}")]
    if args.human_only_tasks:
        lines.append(f"human clips only for {', '.join(args.human_only_tasks)} ({args.episodes} episodes each)")
    if args.human_only_episodes:
        lines.append(f"human clips only of {args.human_only_episodes} more train-split episodes per robot task")
    if args.val_episodes:
        lines.append(f"{args.val_episodes} val-split episodes per task into {args.out / 'val'}")
    if args.test_episodes:
        lines.append(f"{args.test_episodes} sealed test-split episodes per robot task ({', '.join(robot)}), robot "
                     f"clips into {args.out / 'test'}")
    if args.frame_encoder:
        lines.append(f"video encoder: the frozen ImageNet {args.frame_encoder}, projected on the principal components "
                     "of its features on each task's first training episode")
    lines.append(f"{len(units)} shards (units) into {args.out}; placements: {PLACEMENT_SCHEME} "
                 "(awam_dist/data/sources/metaworld.py placement)")
    return lines


def main(argv=None) -> dict:
    args = parse(argv)
    cfg = load_config(args.config)
    check_real_build(args, cfg.model)
    settings = settings_of(args, cfg)
    currents = spread_currents(args.frames, cfg.model, args.clips_per_episode)
    if not currents:
        raise SystemExit(f"--frames {args.frames} is too short for one clip")
    per, total = args.episodes_per_shard, args.episodes + args.human_only_episodes
    units = [Unit(task, block, range(block * per, min(total, (block + 1) * per)))
             for task in args.tasks for block in range((total + per - 1) // per)]
    # held-out episodes are the val placement split's: placements no training episode has
    units += [Unit(task, 0, range(args.val_episodes), split="val") for task in args.tasks if args.val_episodes]
    # sealed test episodes, one unit each (any --test-episodes reuses the finished ones), of the robot tasks
    units += [Unit(task, i, range(i, i + 1), split="test") for task in args.tasks if task not in args.human_only_tasks
              for i in range(args.test_episodes)]
    if args.check:
        plan = plan_of(args, cfg, units, currents)
        print("\n".join(plan))
        return {"plan": plan}
    check_settings(args.out, settings, args.force)
    record = RecordSettings(height=cfg.model.image_height, width=cfg.model.image_width, frames=args.frames,
                            steps_per_frame=args.steps_per_frame, robot_camera=args.robot_camera,
                            human_camera=args.human_camera)

    def calibration_frames():
        """Every frame of both cameras of each task's first training episode (the train split's placements)."""
        return np.concatenate([episode.frames for task in args.tasks
                               for episode in record_episode(task, 0, args.seed, record, "train")])

    encoders = frozen_encoders(args.out, cfg.model, args.seed, args.vae, args.text_encoder, args.tokenizer,
                               args.device, calibration_frames if args.frame_encoder else None)
    maker = ClipMaker(cfg.model, encoders, cfg.data.targets,
                      invalid_affordance=cfg.data.invalid_affordance)

    def human_only(task: str, index: int, split: str) -> bool:
        """Episodes whose robot clips are left out: every one of a human-only task; a robot task's training episodes
        after its first --episodes (further placements of the train split, which only human clips cover)."""
        return task in args.human_only_tasks or (split == "train" and index >= args.episodes)

    def episodes(unit: Unit):
        split = unit.split or "train"
        for index in unit.work:
            for episode in record_episode(unit.prefix, index, args.seed, record, split):
                if episode.kind == ROBOT and human_only(unit.prefix, index, split):
                    continue
                if episode.kind != ROBOT and split == "test":  # the test clips score the policy: robot ones only
                    continue
                yield episode, currents

    with warnings.catch_warnings():  # MetaWorld's policies warn on every episode that they clip to [-1, 1]
        warnings.filterwarnings("ignore", message="Constant.*too high")
        report = build(args.out, units, episodes, maker, settings, desc="metaworld", part=args.part)
    if "pending" in report:
        print(f"{args.out}: part {args.part[0]}/{args.part[1]} done ({report['units']} units); {report['pending']} "
              "units of other parts pending (the last part, or a run without --part, writes stats.json)")
        return report
    print(f"{args.out}: {report['samples']['robot']} robot and {report['samples']['human']} human clips from "
          f"{report['episodes']} episodes; filters {report['filters']}")
    return report


if __name__ == "__main__":
    main()
