"""Closed-loop evaluation on MetaWorld through the policy client, beside the scripted experts on the same episodes.

    python tools/eval_metaworld.py --checkpoint runs/demo/stage2 --tasks reach-v3,button-press-v3 --episodes 5 \
        --out eval.json [--execute 4] [--max-frames 60] [--seed 1000]
    python tools/eval_metaworld.py --server ws://127.0.0.1:8765 --tasks reach-v3 --episodes 5 --out eval.json

Without ``--server`` it loads ``--checkpoint`` (a bundle, run or checkpoint directory, or an
export) and starts a policy server on loopback in this process (the same server as
``tools/serve_policy.py``); with ``--server URL`` it drives a policy that
``tools/serve_policy.py`` (or any server speaking openpi's protocol and sending ``frames_shape``
in its metadata) serves elsewhere, and needs no checkpoint: the frame size and the number of
observed frames come from the server's metadata, and the sampler is the server's (sampler
options here are refused). Either way it talks through
:class:`awam_dist.infer.client.PolicyClient`, so the harness is the one a RoboCasa, CALVIN or
real-robot controller uses. Per task and
episode i, the placement and reset seed come from ``episode_seeds(--seed, task, i)`` (the
default seed 1000 differs from the builders' 0, so these placements are not the training
episodes'); the policy and MetaWorld's scripted expert run the same episodes.

Control follows the data set's recording (awam_dist/data/sources/metaworld.py), as its
builder recorded it in ``build.json`` (``--data DIR``; default: the directory of the checkpoint
config's ``data.stats``, found upward; without one, the recorder's defaults, with a warning):
one action per frame, held for ``steps_per_frame`` simulator steps (default 4, 20 FPS); the
data set's ``robot_camera`` renders each frame at the model's image size; the policy sees the last ``history_frames``
frames (frame 0 repeated before the start, as the training clips do) and the proprio state.
Receding horizon: of each 12-step chunk the first ``--execute`` actions run, then the policy
is asked again. The 7-D action maps back to MetaWorld's ``(dx, dy, dz, grip)`` (dimensions 0,
1, 2 and 6, clipped to [-1, 1]). An episode succeeds when MetaWorld reports success within
``--max-frames`` frames. Beside success, each episode records ``closest_cm``: the closest the
gripper's tool centre came to the task's point (the affordance annotation's point: the puck, the
drawer handle, the button's body, reach's goal), until success or the end: a graded measure that a
handful of successes and failures cannot give (did the policy at least reach the object?). Writes
per-task and overall success rates and mean closest approach with episode counts, seeds and
settings as JSON, and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

os.environ.setdefault("MUJOCO_GL", "osmesa")

from awam_dist.data.sources.metaworld import (RecordSettings, Recorder, episode_seeds, make_env,  # noqa: E402
                                              proprio, scripted_policy, target_point, task_spec)
from awam_dist.infer.client import PolicyClient  # noqa: E402
from awam_dist.infer.sampler import add_sampler_arguments, sampler_overrides  # noqa: E402


def metaworld_action(action7: np.ndarray) -> np.ndarray:
    """(dx, dy, dz, 0, 0, 0, grip) -> MetaWorld's (dx, dy, dz, grip), clipped as the simulator clips it."""
    return np.clip(np.asarray(action7, dtype=np.float64)[[0, 1, 2, 6]], -1.0, 1.0)


def run_episode(task: str, index: int, seed: int, act, settings: RecordSettings, history: int, max_frames: int,
                execute: int) -> dict:
    """One episode; ``act(frames, instruction, state)`` gives a chunk (policy) or None (the scripted expert)."""
    variant, reset_seed, pick = episode_seeds(seed, task, index)
    spec = task_spec(task)
    instruction = spec.instructions[pick % len(spec.instructions)]
    env = make_env(task, seed, variant)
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
    return {"task": task, "episode": index, "variant": variant, "reset_seed": reset_seed, "instruction": instruction,
            "success": success is not None, "success_frame": success, "queries": queries,
            "closest_cm": round(100 * closest, 2)}


def rates(episodes: list[dict]) -> dict:
    """Successes and rate, and the mean closest approach of the gripper to the task's point (cm)."""
    wins = sum(e["success"] for e in episodes)
    closest = [e["closest_cm"] for e in episodes if e.get("closest_cm") is not None]
    return {"successes": wins, "episodes": len(episodes), "rate": wins / len(episodes) if episodes else None,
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


def table(report: dict) -> str:
    lines = [f"{'task':<18} {'policy':>16} {'scripted expert':>16}   closest approach (cm): policy / scripted"]
    for task, row in [*report["tasks"].items(), ("overall", report["overall"])]:
        cells = [f"{r['rate']:.2f} ({r['successes']}/{r['episodes']})" for r in (row["policy"], row["scripted"])]
        closest = " / ".join("-" if r.get("closest_cm") is None else f"{r['closest_cm']:.1f}"
                             for r in (row["policy"], row["scripted"]))
        lines.append(f"{task:<18} {cells[0]:>16} {cells[1]:>16}   {closest}")
    return "\n".join(lines)


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", help="bundle, run or checkpoint directory, or export (not with --server)")
    p.add_argument("--tasks", default="reach-v3", help="comma-separated MetaWorld v3 tasks")
    p.add_argument("--episodes", type=int, default=5, help="episodes per task")
    p.add_argument("--out", required=True, type=Path, help="JSON report")
    p.add_argument("--seed", type=int, default=1000, help="placement and reset seeds of the episodes")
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
    start = time.perf_counter()
    try:
        with PolicyClient(url) as client:
            history, settings = observation_settings(client.metadata, url)
            settings = recorded_settings(settings, build)
            report = {"checkpoint": args.checkpoint and str(args.checkpoint), "server": args.server,
                      "build": build and str(build),
                      "policy": client.metadata.get("model"), "seed": args.seed, "episodes_per_task": args.episodes,
                      "execute": args.execute, "max_frames": args.max_frames,
                      "steps_per_frame": settings.steps_per_frame, "camera": settings.robot_camera,
                      "frames": [history, settings.height, settings.width], "sampler": client.metadata.get("sampler"),
                      "tasks": {}, "episodes": []}
            bar = tqdm(total=2 * len(tasks) * args.episodes, desc="episodes", unit="ep")
            for task in tasks:
                rows = {"policy": [], "scripted": []}
                for index in range(args.episodes):
                    for who, act in (("policy", lambda f, i, s, index=index: client.act(f, i, s, seed=index)),
                                     ("scripted", None)):
                        episode = run_episode(task, index, args.seed, act, settings, history,
                                              args.max_frames, args.execute)
                        rows[who].append(episode)
                        report["episodes"].append({"who": who, **episode})
                        bar.update(1)
                        bar.set_postfix(task=task, policy=sum(e["success"] for e in rows["policy"]),
                                        scripted=sum(e["success"] for e in rows["scripted"]))
                report["tasks"][task] = {who: rates(episodes) for who, episodes in rows.items()}
            bar.close()
    finally:
        if server is not None:
            server.stop()
    report["overall"] = overall(report["episodes"])
    report["seconds"] = round(time.perf_counter() - start, 1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1))
    print(table(report))
    print(f"wrote {args.out} ({report['seconds']} s)")
    return report


if __name__ == "__main__":
    main()
