"""The policy benchmark's evaluation (tools/bench_policy.py): the clips it scores, each trained variant's open and
closed loop beside the baselines', kept in files under OUT so that a rerun or a lever study reuses what it already
scored, and the run of every stage (:func:`run`).

``args`` is the benchmark's settings (see :mod:`awam_dist.eval.benchmark_runs`).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from awam_dist.config import load_config
from awam_dist.data.encoders import FrozenEncoders
from awam_dist.data.shards import read_samples
from awam_dist.data.sources.metaworld import RecordSettings
from awam_dist.data.stats import Normalizer, resolve_stats
from awam_dist.eval import metaworld_loop
from awam_dist.eval.baselines import RIDGES, Ridge, mean_fields, task_means
from awam_dist.eval.benchmark_runs import (STAGE1, TEST_CLIPS_PER_EPISODE, build_data, eval_jobs, held_out_split,
                                          logs_dir, source_commit, split_suffix, task_result, train,
                                          written_after_checkpoint)
from awam_dist.eval.jobs import run_graph
from awam_dist.eval.metrics import grouped
from awam_dist.eval.open_loop import baselines_open_loop, policy_open_loop
from awam_dist.eval.report import make_report, plot
from awam_dist.files import write_text_atomically
from awam_dist.infer.policy import load_policy
from awam_dist.infer.sampler import sampler_overrides


def model_config(args: argparse.Namespace):
    """The Stage I config with the ``model.`` overrides: the shapes and statistics the evaluation reads clips with."""
    return load_config([str(STAGE1)], [o for o in args.overrides if o.startswith("model.")])


def clip_sets(cfg, args: argparse.Namespace) -> dict[str, list[dict]]:
    """Normalised robot clips: 'fit' (every training clip: the baselines' fit), 'train' (the first
    ``--open-loop-clips`` of them, scored), 'val' (the held-out clips of :func:`held_out_split`: every val clip, or
    TEST_CLIPS_PER_EPISODE of each sealed test episode)."""
    data = args.out / "data"
    stats = [str(data / "stats.json")]
    robot = [{"name": "r", "kind": "robot", "shards": [str(data / "robot" / "*.tar")]}]
    held = held_out_split(args)
    val = [{"name": "v", "kind": "robot", "shards": [str(data / held / "robot" / "*.tar")]}]
    fit = read_samples(robot, "robot", cfg.model, 10 ** 9, stats)
    # spread the scored training clips over every task: every k-th clip in sorted order
    k = max(1, len(fit) // max(1, args.open_loop_clips))
    held_out = read_samples(val, "robot", cfg.model, 10 ** 9, stats)
    if held == "test":
        held_out = spread_per_episode(held_out, TEST_CLIPS_PER_EPISODE)
    return {"fit": fit, "train": fit[::k][: args.open_loop_clips], "val": held_out}


def spread_per_episode(samples: list[dict], per_episode: int) -> list[dict]:
    """At most ``per_episode`` clips of each episode, spread evenly over its clips in their stored order."""
    out = []
    for clips in grouped(samples, samples).values():
        picks = np.linspace(0, len(clips) - 1, min(per_episode, len(clips))).round().astype(int)
        out += [clips[i] for i in sorted(set(picks.tolist()))]
    return out


def fitted_ridges(cfg, args: argparse.Namespace, clips: dict) -> dict[str, Ridge]:
    return {name: Ridge(clips["fit"], list(args.tasks), history=cfg.model.history_slots if latents else 0,
                        cache=args.out / "data" / "ridges") for name, (_, latents) in RIDGES.items()}


# ----------------------------------------------------------------------------------------------------- open loop

OPEN_LOOP = "open_loop.json"  # under OUT/VARIANT: its open loop, with what it scored
OPEN_LOOP_SCORES = 4  # what policy_open_loop computes (2: afd peak errors by task, 4: errors per held-out episode,
# for the paired tests); a saved row of another is stale


def open_loop_path(args: argparse.Namespace, variant: str) -> Path:
    """OUT/VARIANT/open_loop.json, of ``--split test`` open_loop-test.json (its held-out clips are the test ones)."""
    return args.out / variant / OPEN_LOOP.replace(".json", f"{split_suffix(args.split)}.json")


def open_loop_key(args: argparse.Namespace, clips: dict, variant: str) -> dict:
    """What a variant's open loop depends on: its newest Stage II checkpoint, the sampler options, the clips, and
    what it scores."""
    latest = args.out / variant / "stage2" / "checkpoints" / "latest"
    return {"checkpoint": latest.read_text().strip() if latest.is_file() else None,
            "sampler": sampler_overrides(args), "clips": {k: len(clips[k]) for k in ("train", "val")},
            "scores": OPEN_LOOP_SCORES}


def scored_open_loop(args: argparse.Namespace, clips: dict, variant: str) -> dict:
    """The variant's open loop, from OUT/VARIANT/open_loop.json when that scored the same checkpoint (and was written
    after it) with the same sampler options and clips, otherwise computed here and written there."""
    path, key = open_loop_path(args, variant), open_loop_key(args, clips, variant)
    if written_after_checkpoint(args, variant, path):
        saved = json.loads(path.read_text())
        if saved.get("key") == key:
            return saved["row"]
    policy = load_policy(args.out / variant / "stage2")
    policy.sampler = replace(policy.sampler, **sampler_overrides(args))
    row = policy_open_loop(policy, clips, variant)
    write_text_atomically(path, json.dumps({"key": key, "row": row}, indent=1))
    return row


def open_loop(args: argparse.Namespace, clips: dict, ridges: dict[str, Ridge]) -> dict:
    tasks = list(args.tasks)
    out = baselines_open_loop(clips, ridges, task_means(clips["fit"], tasks), mean_fields(clips["fit"], tasks))
    for variant in args.variants:
        out[variant] = scored_open_loop(args, clips, variant)
    return out


# ----------------------------------------------------------------------------------------------------- closed loop

RIDGE_SCORES = "ridge_closed_loop.json"  # under OUT/data: the ridge policies' closed loops, by ridge_key
RIDGE_SCORES_VERSION = 2  # 2: every episode's outcome is kept (the paired tests); a row of another is not read


def ridge_closed_loop(args: argparse.Namespace, ridge: Ridge, name: str = "ridge") -> dict:
    """A ridge policy on the evaluation episodes, through the closed loop's episodes and the data set's recording
    settings; one on latents encodes the observed frames with the data set's frozen VAE, as the model's policy
    does. Its rates per task and overall, and every episode."""
    cfg = model_config(args)
    moments = Normalizer(resolve_stats([str(args.out / "data" / "stats.json")]), cfg.model).moments()
    state_mean, state_std = [np.asarray(v, dtype=np.float64) for v in moments["state"]]
    action_mean, action_std = [np.asarray(v, dtype=np.float64) for v in moments["action"]]
    settings = metaworld_loop.recorded_settings(
        RecordSettings(height=cfg.model.image_height, width=cfg.model.image_width), args.out / "data" / "build.json")
    encoders = FrozenEncoders.load(args.out / "data" / "encoders", cfg.model) if ridge.history else None
    training = metaworld_loop.refused_placements(args.out / "data", args.split)
    rows, episodes = {}, []
    bar = tqdm(total=len(args.tasks) * args.eval_episodes, desc=f"closed loop {name}", unit="ep")
    for task in args.tasks:
        def act(frames, instruction, state, task=task):
            latents = encoders.encode_video(frames[None])[0] if encoders is not None else None
            chunk = ridge.predict_one((np.asarray(state, np.float64) - state_mean) / state_std, task, latents)
            return chunk * action_std + action_mean
        task_episodes = []
        for index in range(args.first_episode, args.first_episode + args.eval_episodes):
            task_episodes.append(metaworld_loop.run_episode(task, index, args.eval_seed, act, settings,
                                                            cfg.model.history_frames, args.max_frames, args.execute,
                                                            args.split, training))
            bar.update(1)
        rows[task] = metaworld_loop.rates(task_episodes)
        episodes += task_episodes
    bar.close()
    return {"tasks": rows, "overall": metaworld_loop.rates(episodes), "episodes": episodes}


def ridge_key(args: argparse.Namespace, ridge: Ridge, name: str) -> str:
    """What a ridge policy's closed loop depends on: its fit (``Ridge.fit_key``) and the evaluation settings."""
    digest = hashlib.sha256(json.dumps([ridge.fit_key, name, list(args.tasks), args.eval_episodes, args.eval_seed,
                                        args.split, args.execute, args.max_frames,
                                        [o for o in args.overrides if o.startswith("model.")],
                                        RIDGE_SCORES_VERSION,
                                        # the keys of the scores kept before the option existed stay valid
                                        *([args.first_episode] if args.first_episode else [])]).encode())
    return digest.hexdigest()[:16]


def scored_ridges(args: argparse.Namespace, ridges: dict[str, Ridge]) -> dict:
    """The ridge policies' closed loops, each run once per data set and settings (about 10 minutes for the two on
    the default benchmark): a lever study on a copy of the data set reuses them. The file is replaced, never
    written in place, so that a hard-linked copy of the data set (``cp -al``) keeps its own."""
    path = args.out / "data" / RIDGE_SCORES
    scores = json.loads(path.read_text()) if path.is_file() else {}
    out = {}
    for name, ridge in ridges.items():
        key = ridge_key(args, ridge, name)
        if key in scores:
            print(f"closed loop {name}: scored before on this data set with these settings ({path})")
        else:
            scores[key] = ridge_closed_loop(args, ridge, name)
            write_text_atomically(path, json.dumps(scores, indent=1))
        out[name] = scores[key]
    return out


def closed_loop(args: argparse.Namespace, ridges: dict[str, Ridge]) -> dict:
    """Each variant's closed loop (the per-task jobs a whole run has not run yet, ``--jobs`` at a time), merged into
    OUT/VARIANT/eval.json, and the ridge policies'."""
    todo = {name: job for v in args.variants for name, job in eval_jobs(args, v).items()}
    print(f"closed loop: {len(args.variants)} policies x {len(args.tasks)} tasks x {args.eval_episodes} episodes "
          f"({args.split} split, seeds from {args.eval_seed}; {len(args.variants) * len(args.tasks) - len(todo)} of "
          "the policy-task runs "
          f"already scored); logs in {logs_dir(args)}")
    run_graph(todo, slots=args.jobs)
    out = {}
    for v in args.variants:
        out[v] = metaworld_loop.merge_reports([json.loads(task_result(args, v, t).read_text()) for t in args.tasks])
        write_text_atomically(args.out / v / f"eval{split_suffix(args.split)}.json", json.dumps(out[v], indent=1))
    return {**out, **scored_ridges(args, ridges)}


# ----------------------------------------------------------------------------------------------------- the run

def evaluate_side(args: argparse.Namespace) -> None:
    """``--only ridges`` or ``--only open-loop``: one evaluation step into its cache, which evaluate() then reads."""
    cfg = model_config(args)
    clips = clip_sets(cfg, args)
    if args.only == "ridges":
        scored_ridges(args, fitted_ridges(cfg, args, clips))
    else:
        for variant in args.variants:
            scored_open_loop(args, clips, variant)


def evaluate(args: argparse.Namespace, start: float) -> dict:
    """Every score, the report (OUT/report.json, of the test split OUT/report-test.json) and its picture
    (OUT/bench.png, bench-test.png)."""
    cfg = model_config(args)
    clips = clip_sets(cfg, args)
    ridges = fitted_ridges(cfg, args, clips)
    ol = open_loop(args, clips, ridges)
    ol["clips"] = clips
    cl = closed_loop(args, ridges)
    report = make_report(args, ol, cl, time.perf_counter() - start)
    suffix = split_suffix(args.split)
    (args.out / f"report{suffix}.json").write_text(json.dumps(report, indent=1))
    plot(report, args.out / f"bench{suffix}.png")
    return report


def run(args: argparse.Namespace) -> dict | None:
    """The stages ``args.only`` names (all by default), each resuming where it stopped; the report when it scores."""
    start = time.perf_counter()
    args.commit = source_commit()  # the code this invocation started from (the report is written at its end)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.only in (None, "data"):
        build_data(args)
    if args.only in (None, "train"):
        train(args)
    if args.only in ("ridges", "open-loop"):
        evaluate_side(args)
        return None
    if args.only in (None, "eval"):
        return evaluate(args, start)
    return None
