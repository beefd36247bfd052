"""Closed loop on MetaWorld: episodes of a policy (through :class:`awam_dist.infer.client.PolicyClient`, so the
harness is the one a RoboCasa, CALVIN or real-robot controller uses) and of MetaWorld's scripted expert on the same
placements, with the recording settings of the training data set.

Per task and episode i, the placement and reset seed come from ``episode_seeds(seed, task, i, split)``: the
``dev`` split chooses every setting, the ``test`` split reports it, and neither shares a placement with the data
set's training or held-out episodes (awam_dist/data/sources/metaworld.py ``placement``). Given the training
placements (:func:`training_placements`, read from the data set's shards), an episode on one of them is refused
(:class:`PlacementInTraining`). The ``train`` split is the overfit check's: it replays the training episodes'
placements on purpose (at the builder's seed). Control follows
the data set's recording (awam_dist/data/sources/metaworld.py, as its builder recorded it in ``build.json``): one
action per frame, held for ``steps_per_frame`` simulator steps; the data set's ``robot_camera`` renders each
frame at the model's image size; the policy sees the last ``history`` frames (frame 0 repeated before the start,
as the training clips do) and the proprio state. Receding horizon: of each 12-step chunk the first ``execute``
actions run, then the policy is asked again. The 7-D action maps back to MetaWorld's ``(dx, dy, dz, grip)``
(dimensions 0, 1, 2 and 6, clipped to [-1, 1]). An episode succeeds when MetaWorld reports success within
``max_frames`` frames. Each episode also records ``closest_cm``: the closest the gripper's tool centre came to the
task's point (the affordance annotation's point), until success or the end: a graded measure that a handful of
successes and failures cannot give.
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from awam_dist.data.shard_format import iter_shard
from awam_dist.data.sources.metaworld import (
    Recorder,
    RecordSettings,
    episode_seeds,
    make_env,
    placement_id,
    proprio,
    scripted_policy,
    target_point,
    task_spec,
)
from awam_dist.eval.metrics import success_interval


def metaworld_action(action7: np.ndarray) -> np.ndarray:
    """(dx, dy, dz, 0, 0, 0, grip) -> MetaWorld's (dx, dy, dz, grip), clipped as the simulator clips it."""
    return np.clip(np.asarray(action7, dtype=np.float64)[[0, 1, 2, 6]], -1.0, 1.0)


EVAL_SPLITS = ("dev", "test")
OVERFIT_SPLIT = "train"  # the overfit check replays the training placements (no refusal: that is its point)


class PlacementInTraining(ValueError):
    """A closed-loop episode whose placement the training data holds: it would score a training episode."""


def training_placements(data: Path) -> set[str]:
    """The placements of a MetaWorld data set's training episodes: the ``placement`` of every clip's meta in
    ``data/robot`` and ``data/human`` (held-out clips, under ``data/val``, are not training ones)."""
    found, clips = set(), 0
    for path in sorted([*Path(data).glob("robot/*.tar"), *Path(data).glob("human/*.tar")]):
        for _, _, members, _ in iter_shard(str(path)):
            meta = json.loads(members["meta.json"]) if members and "meta.json" in members else {}
            clips += 1
            if "placement" in meta:
                found.add(meta["placement"])
    if clips and not found:
        raise SystemExit(f"error: the clips of {data} record no placement (built before placements were data): "
                         "rebuild it (tools/build_metaworld.py) to evaluate against it")
    return found


def refused_placements(data: Path | None, split: str) -> set[str] | frozenset:
    """The placements a closed loop of ``split`` must not score: the training ones of the data set at ``data``, none
    without one or for the overfit check (which replays them on purpose)."""
    return training_placements(data) if data is not None and split != OVERFIT_SPLIT else frozenset()


def run_episode(task: str, index: int, seed: int, act, settings: RecordSettings, history: int, max_frames: int,
                execute: int, split: str = "dev", training: set[str] | frozenset = frozenset()) -> dict:
    """One episode of ``split``; ``act(frames, instruction, state)`` gives a chunk (policy) or None (the scripted
    expert). Raises PlacementInTraining when its placement is in ``training``."""
    if split not in (*EVAL_SPLITS, OVERFIT_SPLIT):
        raise ValueError(f"closed-loop episodes come from the {' or '.join(EVAL_SPLITS)} split (or, for the overfit "
                         f"check, {OVERFIT_SPLIT}), not {split!r}")
    bench, variant, reset_seed, pick = episode_seeds(seed, task, index, split)
    spec = task_spec(task)
    instruction = spec.instructions[pick % len(spec.instructions)]
    env = make_env(task, bench, variant)
    where = placement_id(env)
    if where in training:
        env.close()
        raise PlacementInTraining(f"{task} episode {index} of the {split} split (seed {seed}) has placement {where}, "
                                  "which the training data holds: it would score a training episode")
    expert = scripted_policy(task)
    obs, _ = env.reset(seed=reset_seed)
    recorder = Recorder(env, [settings.robot_camera], settings.height, settings.width)
    frames, plan, queries, success = [], [], 0, None
    closest = float(np.linalg.norm(env.tcp_center - target_point(env, obs, task)))
    try:
        for n in range(max_frames):
            frames.append(recorder.rgb(settings.robot_camera))
            if act is None:
                action = np.clip(expert.get_action(obs), -1.0, 1.0)
            else:
                if not plan:
                    window = [frames[max(0, len(frames) - history + k)] for k in range(history)]
                    chunk = act(np.stack(window), instruction, proprio(obs))
                    plan, queries = list(chunk[:execute]), queries + 1
                action = metaworld_action(plan.pop(0))
            for _ in range(settings.steps_per_frame):
                obs, _, _, _, info = env.step(action)
                closest = min(closest, float(np.linalg.norm(env.tcp_center - target_point(env, obs, task))))
                if info.get("success"):
                    success = n + 1
                    break
            if success is not None:
                break
    finally:
        recorder.close()
        env.close()
    return {"task": task, "episode": index, "split": split, "placement": where, "benchmark_seed": bench,
            "variant": variant, "reset_seed": reset_seed, "instruction": instruction,
            "success": success is not None, "success_frame": success, "queries": queries,
            "closest_cm": round(100 * closest, 2)}


def rates(episodes: list[dict]) -> dict:
    """Successes, rate and its 95% Wilson interval, and the mean closest approach of the gripper to the task's
    point (cm)."""
    wins = sum(e["success"] for e in episodes)
    closest = [e["closest_cm"] for e in episodes if e.get("closest_cm") is not None]
    return {"successes": wins, "episodes": len(episodes), "rate": wins / len(episodes) if episodes else None,
            "interval": success_interval(wins, len(episodes)),
            "closest_cm": round(float(np.mean(closest)), 2) if closest else None}


def overall(episodes: list[dict]) -> dict:
    """:func:`rates` of the policy's and of the scripted expert's episodes, over every task."""
    return {who: rates([e for e in episodes if e["who"] == who]) for who in ("policy", "scripted")}


def merge_reports(reports: list[dict]) -> dict:
    """One report of several runs over disjoint tasks (the same policy, seed and settings, e.g. one run per task in
    parallel): their tasks and episodes together, the overall rates over all of them, the seconds summed."""
    tasks = [t for r in reports for t in r["tasks"]]
    if len(set(tasks)) != len(tasks):
        raise ValueError(f"reports over overlapping tasks: {tasks}")
    merged = {**reports[0], "tasks": {t: row for r in reports for t, row in r["tasks"].items()},
              "episodes": [e for r in reports for e in r["episodes"]]}
    merged["overall"] = overall(merged["episodes"])
    merged["seconds"] = round(sum(r["seconds"] for r in reports), 1)
    return merged


def observation_settings(metadata: dict, url: str) -> tuple[int, RecordSettings]:
    """(observed frames per query, camera settings) from the ``frames_shape`` [P, H, W, 3] a server announces."""
    shape = metadata.get("frames_shape")
    if not (isinstance(shape, list) and len(shape) == 4 and all(type(n) is int and n > 0 for n in shape)
            and shape[3] == 3):
        raise SystemExit(f"error: the policy server at {url} announces no frames_shape [P, H, W, 3] in its metadata "
                         f"(got {shape!r}); is it tools/serve_policy.py?")
    return shape[0], RecordSettings(height=shape[1], width=shape[2])


def find_build(start: str | Path) -> Path | None:
    """The ``build.json`` a builder wrote at a data set's root: searched from ``start`` upward."""
    for directory in [Path(start), *Path(start).parents]:
        if (directory / "build.json").is_file():
            return directory / "build.json"
    return None


def recorded_settings(settings: RecordSettings, build: Path | None) -> RecordSettings:
    """``settings`` with the steps per frame and the robot camera the data set was recorded with."""
    if build is None:
        print("warning: no build.json of the training data set found (give --data): steps per frame and camera "
              f"are the recorder's defaults ({settings.steps_per_frame}, {settings.robot_camera})")
        return settings
    recorded = json.loads(Path(build).read_text())
    image = recorded.get("model", {}).get("image")
    if image and list(image) != [settings.height, settings.width]:
        raise SystemExit(f"error: {build} records {image[0]} x {image[1]} frames, the policy takes "
                         f"{settings.height} x {settings.width}")
    return replace(settings, steps_per_frame=int(recorded.get("steps_per_frame", settings.steps_per_frame)),
                   robot_camera=str(recorded.get("robot_camera", settings.robot_camera)))


def evaluate_client(client, url: str, tasks: list[str], episodes: int, seed: int, execute: int, max_frames: int,
                    build: Path | None, split: str = "dev", first: int = 0) -> dict:
    """The policy served at ``client`` and the scripted expert on ``episodes`` episodes per task of ``split``,
    episodes ``first`` to ``first + episodes - 1``: the report (its settings, per-task and overall rates, every
    episode). With the data set's ``build``, an episode on one of its training placements is refused."""
    history, settings = observation_settings(client.metadata, url)
    settings = recorded_settings(settings, build)
    training = refused_placements(Path(build).parent if build is not None else None, split)
    report = {"policy": client.metadata.get("model"), "build": build and str(build), "seed": seed, "split": split,
              "episodes_per_task": episodes, "first_episode": first, "execute": execute, "max_frames": max_frames,
              "steps_per_frame": settings.steps_per_frame, "camera": settings.robot_camera,
              "frames": [history, settings.height, settings.width], "sampler": client.metadata.get("sampler"),
              "tasks": {}, "episodes": []}
    start = time.perf_counter()
    bar = tqdm(total=2 * len(tasks) * episodes, desc="episodes", unit="ep")
    for task in tasks:
        rows = {"policy": [], "scripted": []}
        for index in range(first, first + episodes):
            for who, act in (("policy", lambda f, i, s, index=index: client.act(f, i, s, seed=index)),
                             ("scripted", None)):
                episode = run_episode(task, index, seed, act, settings, history, max_frames, execute, split,
                                      training)
                rows[who].append(episode)
                report["episodes"].append({"who": who, **episode})
                bar.update(1)
                bar.set_postfix(task=task, policy=sum(e["success"] for e in rows["policy"]),
                                scripted=sum(e["success"] for e in rows["scripted"]))
        report["tasks"][task] = {who: rates(episodes) for who, episodes in rows.items()}
    bar.close()
    report["overall"] = overall(report["episodes"])
    report["seconds"] = round(time.perf_counter() - start, 1)
    return report
