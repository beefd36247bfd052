"""The policy benchmark's processes (tools/bench_policy.py): the MetaWorld builders, the trainings of each variant
(Stage I then Stage II through the project's launchers) and the closed-loop evaluations, as commands, whether each
is already done, and the graph that runs them.

``args`` is the benchmark's settings: the namespace that tools/bench_policy.py's parser makes (``out``, ``tasks``,
``variants``, ``jobs``, the data set's and the evaluation's sizes, the sampler options, ``overrides``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from tqdm import tqdm

from awam_dist.config import load_config
from awam_dist.distributed.checkpoint import step_name
from awam_dist.distributed.verify import completeness_problem
from awam_dist.eval.jobs import REPO, child_env, run_all, run_graph
from awam_dist.infer.sampler import sampler_overrides

PY = sys.executable
TASKS = ("reach-v3", "push-v3", "drawer-open-v3", "button-press-v3")
STAGE1, STAGE2 = REPO / "configs" / "stage1_small.yaml", REPO / "configs" / "stage2_small.yaml"
ABLATIONS = REPO / "configs" / "ablations"
# Every variant the benchmark trains: its (Stage I, Stage II) ablation layers. The four rows of the paper's human x
# affordance table (docs/benchmarks.md); the w/o Human layers keep robot exposure and update counts those of the full
# run (configs/ablations/no_human_data.yaml), and Stage II trains on robot clips alone in every variant.
VARIANT_LAYERS = {"full": ((), ()),
                  "no_affordance": ((ABLATIONS / "no_affordance.yaml",), (ABLATIONS / "no_affordance.yaml",)),
                  "no_human": ((ABLATIONS / "no_human_data.yaml",), ()),
                  "no_human_no_affordance": ((ABLATIONS / "no_human_no_affordance.yaml",),
                                             (ABLATIONS / "no_affordance.yaml",))}
VARIANTS = tuple(VARIANT_LAYERS)
HUMAN_TABLE = ("full", "no_human", "no_human_no_affordance", "no_affordance")  # the paper's row order
TOOL = REPO / "tools" / "bench_policy.py"  # the command line, run again for a whole run's side jobs

TEST_EPISODES = 25  # closed-loop episodes per task of the test split, at least (the preset's count is dev's)
# The open loop of --split test scores sealed clips of test placements (OUT/data/test, built at the first --split test):
# episodes per robot task, and clips scored per episode (spread over its current frames). Per-episode paired tests
# need episodes; an episode's clips share frames.
TEST_CLIP_EPISODES, TEST_CLIPS_PER_EPISODE = 10, 3
# settings of a whole run; the command line overrides each
PRESETS = {
    # 40 frames per episode: a clip's current frame can be any of 0-27 (its 12 future frames must be recorded), which
    # covers the whole task (the scripted expert succeeds by frame 23) and the closed loop's queries until then; 15
    # clips per episode: a current frame about every 2nd of those, where closed loop asks every 4th
    # The default is the paper's human x affordance table: button-press has human clips only, and each robot task 20
    # more training placements that only human clips cover (docs/benchmarks.md, "The human x affordance table").
    # The chunk's flow starts from zero noise (the paper's sampler draws it from N(0, 1); --action-noise 1): chosen
    # on dev, 15/40 against 5/40 (McNemar p = 0.002; docs/benchmarks.md, "The sampler's action noise"). The video
    # encoder is the frozen ImageNet EfficientNet-Lite0, chosen on dev (docs/benchmarks.md, "A frozen pretrained
    # image encoder"); "none" is the tiny random VAE of the runs before it. Stage II runs 2,500 updates where
    # configs/stage2_small.yaml has 1,000: chosen on dev, 22/40 against 16/40 (docs/benchmarks.md, "Stage II 2.5
    # times as long").
    "bench": {"episodes": 20, "val_episodes": 2, "frames": 40, "clips_per_episode": 15, "stage1_steps": None,
              "stage2_steps": 2500, "open_loop_clips": 48, "eval_episodes": 10, "jobs": 2,
              "human_only_tasks": "button-press-v3", "human_only_episodes": 20, "variants": ",".join(HUMAN_TABLE),
              "action_noise": 0.0, "frame_encoder": "efficientnet-lite0"},
    # a smoke check of a whole run (--quick): the bench's model, data shapes, tasks, variants and code path at a
    # few episodes and updates, with 10-step samplers (a documented option); about 10 minutes, numbers mean nothing
    "quick": {"episodes": 2, "val_episodes": 1, "frames": 40, "clips_per_episode": 6, "stage1_steps": 160,
              "stage2_steps": 40, "open_loop_clips": 16, "eval_episodes": 2, "jobs": 2, "world_steps": 10,
              "action_steps": 10, "action_noise": 0.0, "human_only_tasks": "button-press-v3", "human_only_episodes": 2,
              "variants": ",".join(HUMAN_TABLE), "frame_encoder": "efficientnet-lite0",
              "overrides": ["schedule.calibration_steps=40", "schedule.world_warmup_steps=40",
                            "schedule.p_joint.steps=60", "schedule.p_sync.steps=60",
                            "schedule.p_predicted_world.steps=60", "log.val_every=40", "checkpoint.every=40"]},
    # the same pipeline at a toy size, for tests: minutes become seconds, numbers mean nothing
    "tiny": {"episodes": 1, "val_episodes": 1, "frames": 20, "clips_per_episode": 2, "stage1_steps": 3,
             "stage2_steps": 2, "open_loop_clips": 2, "eval_episodes": 1, "jobs": 2,
             "tasks": "reach-v3", "world_steps": 2, "action_steps": 2, "refine_steps": 1,
             "max_frames": 4, "human_only_tasks": "", "human_only_episodes": 0, "variants": "full,no_affordance",
             "frame_encoder": "none",
             "overrides": ["schedule.calibration_steps=1", "schedule.world_warmup_steps=1", "log.val_every=0",
                           "model.world.num_layers=1", "model.action.num_layers=1", "checkpoint.every=2"]},
}


def split_suffix(split: str) -> str:
    """What a split's results add to their file names: nothing for dev, ``-test`` (``-train``) otherwise."""
    return "" if split == "dev" else f"-{split}"


def logs_dir(args: argparse.Namespace) -> Path:
    """OUT/logs, of another split than dev OUT/logs-SPLIT (a test split keeps the dev run's logs)."""
    return args.out / f"logs{split_suffix(args.split)}"


def held_out_split(args: argparse.Namespace) -> str:
    """Whose clips the open loop holds out: the val episodes for dev and the overfit check (they also chose Stage I's
    checkpoints), the sealed test episodes for ``--split test`` (no choice ever read them)."""
    return "test" if args.split == "test" else "val"


def split_settings(args: argparse.Namespace) -> str | None:
    """The command line's split settings, before the preset fills the rest; a usage problem, or None. ``--overfit``
    replays the training placements (the ``train`` split at the builder's seed 0, every training episode, 2 per
    task by default) on the full model; ``--split test`` scores at least TEST_EPISODES episodes per task."""
    if getattr(args, "quick", False):
        if args.overfit or args.split != "dev" or args.preset != "bench":
            return "--quick is a dev smoke check of a whole run; it takes no --overfit, --split or --preset"
        args.preset, args.out = "quick", args.out or REPO / "runs" / "bench-quick"
    if args.overfit:
        if args.split != "dev":
            return "--overfit replays the training placements; it takes no --split"
        if args.first_episode:
            return "--overfit replays the training episodes from the first; it takes no --first-episode"
        args.split, args.eval_seed = "train", 0
        args.episodes = args.episodes or 2
        args.eval_episodes = args.episodes
        args.out = args.out or REPO / "runs" / "bench-overfit"
        args.variants = args.variants or "full"
        args.human_only_tasks = "" if args.human_only_tasks is None else args.human_only_tasks
        args.human_only_episodes = args.human_only_episodes or 0
    args.out = args.out or REPO / "runs" / "bench-policy"
    if args.split == "test":
        if args.eval_episodes is not None and args.eval_episodes < TEST_EPISODES:
            return f"--split test scores at least {TEST_EPISODES} episodes per task (got {args.eval_episodes})"
        args.eval_episodes = args.eval_episodes or TEST_EPISODES
    return None


# ----------------------------------------------------------------------------------------------------- data

def build_args(args: argparse.Namespace) -> list[str]:
    return [str(REPO / "tools" / "build_metaworld.py"), "--toy", "--out", str(args.out / "data"),
            "--config", str(STAGE1), "--episodes", str(args.episodes), "--val-episodes", str(args.val_episodes),
            "--tasks", ",".join(args.tasks), "--frames", str(args.frames),
            "--clips-per-episode", str(args.clips_per_episode), "--episodes-per-shard", "2",
            *(["--human-only-tasks", ",".join(args.human_only_tasks)] if args.human_only_tasks else []),
            *(["--human-only-episodes", str(args.human_only_episodes)] if args.human_only_episodes else []),
            *(["--test-episodes", str(TEST_CLIP_EPISODES)] if args.split == "test" else []),
            *(["--frame-encoder", args.frame_encoder] if getattr(args, "frame_encoder", None) not in (None, "none")
              else [])]


def build_commands(args: argparse.Namespace) -> list[tuple[list[str], dict, Path]]:
    """One builder per part (``--part i/n``, n = ``--jobs``), each single-threaded."""
    n = max(1, args.jobs)
    return [([PY, *build_args(args), "--part", f"{i}/{n}"], child_env(1), logs_dir(args) / f"build-{i}.log")
            for i in range(n)]


def sealed_units(args: argparse.Namespace) -> int:
    """The sealed test clips' units (one per episode of a robot task) that a ``--split test`` build makes."""
    robot_tasks = [t for t in args.tasks if t not in args.human_only_tasks]
    return TEST_CLIP_EPISODES * len(robot_tasks) if args.split == "test" else 0


def units_total(args: argparse.Namespace) -> int:
    per_task = (args.episodes + args.human_only_episodes + 1) // 2 + (1 if args.val_episodes else 0)
    return per_task * len(args.tasks) + sealed_units(args)


def build_data(args: argparse.Namespace) -> dict:
    """OUT/data, built (or finished) by the builder's parts; a ``--split test`` run adds the sealed test clips to it
    (a new unit's shards only: the training and held-out files stay as they were)."""
    data = args.out / "data"
    sealed = len(list((data / "reports").glob("test-*.json"))) if (data / "reports").is_dir() else 0
    if not (data / "stats.json").is_file() or not (data / "report.json").is_file() or sealed < sealed_units(args):
        bar = tqdm(total=units_total(args), desc="data (units)", unit="unit")
        def progress():
            bar.n = len(list((data / "reports").glob("*.json"))) if (data / "reports").is_dir() else 0
            bar.refresh()
        run_all(build_commands(args), progress)
        bar.close()
        if not (data / "stats.json").is_file():  # a finishing pass: every unit is done, it writes the totals
            run_all([([PY, *build_args(args)], child_env(args.jobs), logs_dir(args) / "build.log")])
    report = json.loads((data / "report.json").read_text())
    print(f"data: {report['samples']} clips from {report['episodes']} episodes, filters {report['filters']}")
    return report


def data_layers(args: argparse.Namespace) -> dict[str, Path]:
    """Config layers pointing Stage I (robot + human) and Stage II (robot) at OUT/data."""
    data = args.out / "data"
    robot = {"name": "metaworld_robot", "kind": "robot", "shards": [str(data / "robot" / "*.tar")]}
    human = {"name": "metaworld_human", "kind": "human", "shards": [str(data / "human" / "*.tar")]}
    val_robot = {"name": "metaworld_robot_val", "kind": "robot", "shards": [str(data / "val" / "robot" / "*.tar")]}
    val_human = {"name": "metaworld_human_val", "kind": "human", "shards": [str(data / "val" / "human" / "*.tar")]}
    layers = {"stage1": {"data": {"sources": [robot, human], "validation": [val_robot, val_human],
                                  "stats": [str(data / "stats.json")]}},
              "stage2": {"data": {"sources": [robot], "validation": [val_robot], "stats": [str(data / "stats.json")]}}}
    paths = {}
    for stage, layer in layers.items():
        paths[stage] = args.out / f"data_{stage}.yaml"
        paths[stage].parent.mkdir(parents=True, exist_ok=True)
        paths[stage].write_text(json.dumps(layer, indent=1))  # JSON is YAML
    return paths


# ----------------------------------------------------------------------------------------------------- training

def train_commands(args: argparse.Namespace, variant: str) -> list[list[str]]:
    """Stage I then Stage II of one variant, through the project's launchers (single process each)."""
    layers = data_layers(args)
    first, second = ([a for layer in stage for a in ("--config", str(layer))] for stage in VARIANT_LAYERS[variant])
    common = [f"run.seed={args.seed}", *args.overrides]
    stage1 = args.out / variant / "stage1"
    stage2 = args.out / variant / "stage2"
    cmd1 = [PY, str(REPO / "launch" / "stage1.py"), "--config", str(STAGE1), "--config", str(layers["stage1"]),
            *first, f"run.dir={stage1}", *common]
    cmd2 = [PY, str(REPO / "launch" / "stage2.py"), "--config", str(STAGE2), "--config", str(layers["stage2"]),
            *second, f"run.dir={stage2}", f"run.init_from={stage1}", *common]
    if args.stage1_steps:
        cmd1.append(f"train.steps={args.stage1_steps}")
    if args.stage2_steps:
        cmd2.append(f"train.steps={args.stage2_steps}")
    if "no_affordance" in variant:
        # after any override: the ablation has no codec to calibrate, and skips the full model's codec-only
        # updates, so that both train the same World warmup and Action phase (the same expert budget)
        full = config_of(train_commands(args, "full")[0])
        expert_updates = max(1, full.train.steps - full.schedule.calibration_steps)
        cmd1 += ["schedule.calibration_steps=0", f"train.steps={expert_updates}"]
        cmd2.append("schedule.calibration_steps=0")
    return [cmd1, cmd2]


def last_step(run_dir: Path) -> int:
    path = run_dir / "metrics.jsonl"
    if not path.is_file():
        return 0
    step = 0
    with path.open() as f:
        for line in f:
            try:
                step = max(step, int(json.loads(line).get("step", 0)))
            except (ValueError, AttributeError):
                continue
    return step


def finished(run_dir: Path, steps: int) -> bool:
    """The run holds a complete checkpoint of its last step: its command is not launched again (so overrides for a
    later stage, such as a Stage II lever's ``model.loss`` key, need not match the config it was trained with)."""
    return completeness_problem(run_dir / "checkpoints" / step_name(steps)) is None


def config_of(cmd: list[str]):
    """The config that a launcher command trains with (its --config layers and overrides)."""
    configs = [cmd[i + 1] for i, a in enumerate(cmd) if a == "--config"]
    overrides = [a for a in cmd if "=" in a and not a.startswith("-")]
    return load_config(configs, overrides)


def steps_of(cmd: list[str]) -> int:
    return config_of(cmd).train.steps


def source_commit() -> str | None:
    """The checkout's commit, with ``+dirty`` when tracked files differ from it; None outside a git checkout."""
    try:
        head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None
    return head + ("+dirty" if dirty else "")


def training_threads(args: argparse.Namespace) -> int:
    return args.threads or max(1, args.jobs // len(args.variants))


def train(args: argparse.Namespace) -> None:
    """Both variants at once, Stage I -> Stage II each, a process per stage with ``training_threads``; in a whole
    run, each variant's evaluation jobs after its Stage II."""
    threads = training_threads(args)
    chains = {v: train_commands(args, v) for v in args.variants}
    totals = {v: [steps_of(c) for c in cmds] for v, cmds in chains.items()}
    bars = {v: tqdm(total=sum(totals[v]), desc=f"train {v}", unit="step", position=i)
            for i, v in enumerate(args.variants)}

    def progress():
        for v, bar in bars.items():
            bar.n = min(last_step(args.out / v / "stage1"), totals[v][0]) + last_step(args.out / v / "stage2")
            bar.refresh()

    # each variant goes on to its Stage II as soon as its own Stage I is done (the ablation's is cheaper)
    jobs, after = {}, {}
    for v in args.variants:
        for stage, cmd in enumerate(chains[v]):
            if not finished(args.out / v / f"stage{stage + 1}", totals[v][stage]):
                name = f"{v}-stage{stage + 1}"
                jobs[name] = (cmd, child_env(threads), logs_dir(args) / f"{name}.log")
                after[name] = [f"{v}-stage1"] if stage and f"{v}-stage1" in jobs else []
    if args.only is None:
        # a whole run then evaluates each variant on the cores the other's longer training leaves idle: its closed
        # loop, one job per task, and its open loop; and the ridge policies' closed loops once the variant that
        # trains for the fewest updates is trained, last in priority (on a core that nothing else needs). Of the jobs
        # ready, the full model's come first: they end the run.
        for v in args.variants:
            trained = [f"{v}-stage2"] if f"{v}-stage2" in jobs else []
            for name, job in eval_jobs(args, v, every=bool(trained)).items():
                jobs[name], after[name] = job, trained
            name = f"{v}-open-loop"
            jobs[name] = (side_command(args, "open-loop", v), child_env(1), logs_dir(args) / f"{name}.log")
            after[name] = trained
        first = min(args.variants, key=lambda v: sum(totals[v]))
        jobs["ridges"] = (side_command(args, "ridges"), child_env(1), logs_dir(args) / "ridges.log")
        after["ridges"] = [n for n in (f"{first}-stage1", f"{first}-stage2") if n in jobs]
        print(f"training {', '.join(args.variants)}; each is evaluated after its training, and the ridge policies "
              f"after {first}'s training; logs in {logs_dir(args)}")
    run_graph(jobs, after, args.jobs, progress)
    for bar in bars.values():
        bar.close()


def side_command(args: argparse.Namespace, step: str, variant: str | None = None) -> list[str]:
    """This benchmark's command line again for one evaluation step (``--only ridges`` or ``--only open-loop``)."""
    return [PY, str(TOOL), *args.argv, "--out", str(args.out), "--only", step,
            *(["--variants", variant] if variant else [])]  # the later flags win; the job runs in the repository


# ----------------------------------------------------------------------------------------------------- closed loop

def task_result(args: argparse.Namespace, variant: str, task: str) -> Path:
    """Where the variant's closed loop on one task of ``args.split`` lands (OUT/VARIANT/eval.json merges dev's,
    OUT/VARIANT/eval-test.json test's)."""
    return args.out / variant / f"eval{split_suffix(args.split)}" / f"{task}.json"


def eval_command(args: argparse.Namespace, variant: str, task: str) -> list[str]:
    """tools/eval_metaworld.py on one task: the tasks' episodes run as separate jobs, two at a time on two cores
    (each episode's placement and sampler seed depend on its task and index only, so the split changes nothing)."""
    cmd = [PY, str(REPO / "tools" / "eval_metaworld.py"), "--checkpoint", str(args.out / variant / "stage2"),
           "--data", str(args.out / "data"), "--tasks", task, "--episodes", str(args.eval_episodes),
           "--seed", str(args.eval_seed), "--first-episode", str(args.first_episode), "--split", args.split,
           "--execute", str(args.execute),
           "--max-frames", str(args.max_frames),
           "--out", str(task_result(args, variant, task))]
    for key, value in sampler_overrides(args).items():
        cmd += [f"--{key.replace('_', '-')}", str(value)]
    return cmd


def written_after_checkpoint(args: argparse.Namespace, variant: str, result: Path) -> bool:
    """Whether ``result`` exists and was written after the variant's newest Stage II checkpoint."""
    latest = args.out / variant / "stage2" / "checkpoints" / "latest"
    return result.is_file() and latest.is_file() and result.stat().st_mtime >= latest.stat().st_mtime


def evaluated(args: argparse.Namespace, variant: str, task: str) -> bool:
    """Whether the variant's closed loop on ``task`` scores its newest Stage II checkpoint (it was written after it)
    with the episodes, settings and sampler options given here."""
    result = task_result(args, variant, task)
    if not written_after_checkpoint(args, variant, result):
        return False
    report = json.loads(result.read_text())
    sampler = report.get("sampler") or {}
    settings = {"seed": args.eval_seed, "split": args.split, "episodes_per_task": args.eval_episodes,
                "execute": args.execute, "max_frames": args.max_frames}
    return (list(report.get("tasks", {})) == [task] and all(report.get(k) == v for k, v in settings.items())
            and report.get("first_episode", 0) == args.first_episode
            and all(sampler.get(key) == value for key, value in sampler_overrides(args).items()))


def eval_jobs(args: argparse.Namespace, variant: str, every: bool = False) -> dict:
    """The variant's closed-loop jobs still to run (``every``: all, for a checkpoint still to be trained), one per
    task, single-threaded: ``{name: (cmd, env, log)}``."""
    return {f"{variant}-eval-{task}": (eval_command(args, variant, task), child_env(1),
                                       logs_dir(args) / f"{variant}-eval-{task}.log")
            for task in args.tasks if every or not evaluated(args, variant, task)}
