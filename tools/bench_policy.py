"""The policy benchmark (`make bench-policy`): build a MetaWorld data set, train the CPU-scale model and its
no_affordance ablation through Stage I and Stage II, and compare them with simple baselines, open and closed loop.

    python tools/bench_policy.py --out runs/bench-policy            # the benchmark (about 50 minutes on 2 idle cores)
    python tools/bench_policy.py --out /tmp/bp --preset tiny        # the same pipeline in about a minute (tests)
    python tools/bench_policy.py --out runs/bench-policy --only eval --world-steps 10 --action-steps 10

Every stage reuses the project's tools and resumes where it stopped (rerun the same command):

1. **Data** (``OUT/data``): tools/build_metaworld.py with tiny random encoders (``--toy``) at the shapes
   of configs/stage1_small.yaml, ``--episodes`` training and ``--val-episodes`` held-out episodes of
   ``--frames`` frames (40: a clip's current frame can be 0-27, the whole task) per task of ``--tasks``,
   robot clips from one camera and action-free "human" clips from another. The build runs as ``--jobs``
   processes ``--part i/n`` with one thread each (``OMP_NUM_THREADS=1``: each builder's numpy/torch would
   otherwise start a thread per core and the parts oversubscribe the machine); finished shards are skipped,
   and a last pass without ``--part`` writes stats.json.
2. **Training** (``OUT/full/{stage1,stage2}``, ``OUT/no_affordance/{stage1,stage2}``): launch/stage1.py
   then launch/stage2.py with configs/stage{1,2}_small.yaml, the ablation with
   configs/ablations/no_affordance.yaml layered on both, the same batch and the same expert updates (the
   same budget: the ablation has no codec and skips the full model's codec-only calibration updates);
   ``OUT/data_stage{1,2}.yaml`` are the layers that point the configs at ``OUT/data``. The two variants
   train at the same time, one single-process job per stage with ``--threads`` (default ``--jobs // 2``)
   threads (a variant starts its Stage II when its own Stage I is done, and in a whole run its evaluation
   jobs when its Stage II is done; at most ``--jobs`` jobs run at a time, the full model's first when several
   are ready, since its longer training ends the run). A finished run (a complete checkpoint of its last step)
   is not launched again. ``--variants full`` trains one variant (a lever study).
3. **Evaluation**: open loop on the training clips (the first ``--open-loop-clips``) and on every
   held-out clip, the paper's sampler (35 + 35 + 8 steps unless ``--world-steps/--action-steps/
   --refine-steps`` say fewer; the defaults come from the config's ``sampler``) from a fixed seed:
   action MSE in normalised units beside four baselines fitted on the training clips only (zeros, the
   per-task mean chunk, and two ridge regressions of the chunk: ``ridge`` on [state, one-hot task, 1] and
   ``ridge_latents`` on the same plus the flattened history RGB latents, the model's own visual input; each
   penalty chosen from ``RIDGE_LAMBDAS`` by cross-validation over training episodes), and the afd peak
   error of the predicted World (pixels between the argmax of the predicted and the target field, over
   held-out robot clips' frames with a field) beside the per-task mean training field. Closed loop:
   tools/eval_metaworld.py per trained variant and task, single-threaded, ``--jobs`` at a time (after its
   training, or here if its ``OUT/VARIANT/eval/TASK.json`` is older than its newest checkpoint or used other
   settings or sampler options; merged into ``OUT/VARIANT/eval.json``), ``--eval-episodes`` per task from
   ``--eval-seed`` (1000: placements and reset seeds disjoint from the builder's seed 0), beside
   MetaWorld's scripted expert on the same episodes (from the same report) and both ridge policies (a
   chunk executed as the model's: ``--execute`` actions, then asked again; ``ridge_latents`` encodes the
   observed frames with the data set's VAE, as the policy does). The ridge policies are deterministic given
   the data set, so their closed loops run once per fit and evaluation settings and are kept in
   ``OUT/data/ridge_closed_loop.json`` (a lever study on a copy of the data set reuses them), their fits in
   ``OUT/data/ridges/FIT_KEY.npz`` (the side job and the report use the same weights). A variant's open
   loop is kept in ``OUT/VARIANT/open_loop.json`` with the checkpoint, sampler options and clips it scored. A
   whole run scores each variant's closed loop (a job per task) and open loop (``--only open-loop``) right
   after its training, and the ridge policies after the cheaper variant's evaluation (``--only ridges``), on
   the core that the other variant's longer training leaves idle; what is left at the end is reading those
   files and the baselines' open loop.

Writes ``OUT/report.json`` (the keys of issue 13; MSE on normalised actions of held-out clips, rates in
[0, 1]; ``closest_cm``: eval_metaworld's mean closest approach of the gripper to the task's point, overall
and per task), ``OUT/bench.png`` (success per task and policy, beside the MSE and afd panels) and prints one
table. One training seed (``--seed``) per run; a second seed is a second run (``--seed 1``, another
``--out``; a copy of ``OUT/data`` skips the build).
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "osmesa")

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable
TASKS = ("reach-v3", "push-v3", "drawer-open-v3", "button-press-v3")
VARIANTS = ("full", "no_affordance")
RIDGE_LAMBDAS = (0.1, 1.0, 10.0, 100.0, 1000.0)  # chosen by cross-validation on training episodes, never on held-out
RIDGE_FOLDS = 5
# the linear baselines, by report key: (label, whether it also reads the history RGB latents the model sees)
RIDGES = {"ridge": ("ridge(state, task)", False), "ridge_latents": ("ridge(state, task, latents)", True)}
STAGE1, STAGE2 = REPO / "configs" / "stage1_small.yaml", REPO / "configs" / "stage2_small.yaml"
ABLATION = REPO / "configs" / "ablations" / "no_affordance.yaml"

# settings of a whole run; the command line overrides each
PRESETS = {
    # 40 frames per episode: a clip's current frame can be any of 0-27 (its 12 future frames must be recorded), which
    # covers the whole task (the scripted expert succeeds by frame 23) and the closed loop's queries until then; 15
    # clips per episode: a current frame about every 2nd of those, where closed loop asks every 4th
    "bench": {"episodes": 20, "val_episodes": 2, "frames": 40, "clips_per_episode": 15, "stage1_steps": None,
              "stage2_steps": None, "open_loop_clips": 48, "eval_episodes": 10, "jobs": 2},
    # the same pipeline at a toy size, for tests: minutes become seconds, numbers mean nothing
    "tiny": {"episodes": 1, "val_episodes": 1, "frames": 20, "clips_per_episode": 2, "stage1_steps": 3,
             "stage2_steps": 2, "open_loop_clips": 2, "eval_episodes": 1, "jobs": 2,
             "tasks": "reach-v3,button-press-v3", "world_steps": 2, "action_steps": 2, "refine_steps": 1,
             "max_frames": 4,
             "overrides": ["schedule.calibration_steps=1", "schedule.world_warmup_steps=1", "log.val_every=0",
                           "model.world.num_layers=1", "model.action.num_layers=1", "checkpoint.every=2"]},
}


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", type=Path, default=REPO / "runs" / "bench-policy")
    p.add_argument("--preset", choices=sorted(PRESETS), default="bench")
    p.add_argument("--only", choices=("data", "train", "eval", "ridges", "open-loop"),
                   help="run one stage (the earlier ones must be done). ridges: score the ridge policies' closed "
                   "loops; open-loop: score the --variants open loop (what a whole run runs beside its training)")
    p.add_argument("--tasks", help=f"comma-separated MetaWorld v3 tasks (default {','.join(TASKS)})")
    p.add_argument("--episodes", type=int, help="training episodes per task")
    p.add_argument("--val-episodes", type=int, help="held-out episodes per task")
    p.add_argument("--frames", type=int, help="frames recorded per episode (a clip's current frame: 0 to frames - 13)")
    p.add_argument("--clips-per-episode", type=int)
    p.add_argument("--stage1-steps", type=int, help="Stage I updates (default: configs/stage1_small.yaml)")
    p.add_argument("--stage2-steps", type=int, help="Stage II updates (default: configs/stage2_small.yaml)")
    p.add_argument("--seed", type=int, default=0, help="training seed (run.seed)")
    p.add_argument("--open-loop-clips", type=int, help="training clips scored open loop (held-out: all)")
    p.add_argument("--eval-episodes", type=int, help="closed-loop episodes per task")
    p.add_argument("--eval-seed", type=int, default=1000, help="closed-loop placements (the builder uses 0)")
    p.add_argument("--execute", type=int, default=4, help="actions of each chunk executed before asking again")
    p.add_argument("--max-frames", type=int, help="frames per closed-loop episode (default 60)")
    p.add_argument("--world-steps", type=int, help="fewer sampler steps than the paper's 35 (documented option)")
    p.add_argument("--action-steps", type=int)
    p.add_argument("--refine-steps", type=int)
    p.add_argument("--action-noise", type=float, help="std of the chunk's starting noise (default: the config's "
                   "sampler.action_noise; 0: the deterministic flow, a documented option)")
    p.add_argument("--variants", default=",".join(VARIANTS),
                   help=f"comma-separated of {','.join(VARIANTS)} (one variant: a lever study; default both)")
    p.add_argument("--jobs", type=int, help="processes at a time (default 2: the cores of this machine)")
    p.add_argument("--threads", type=int, help="threads per training process (default jobs // variants). The count "
                   "changes the rounding, which after a Stage I acts like another seed: a one-variant lever study "
                   "compared with a run of both variants needs the same --threads (1 at the defaults)")
    p.add_argument("overrides", nargs="*", help="dotted.key=value overrides for both stages and variants")
    args = p.parse_args(argv)
    preset = PRESETS[args.preset]
    for key, value in preset.items():
        if key != "overrides" and getattr(args, key, None) is None:
            setattr(args, key, value)
    args.tasks = [t for t in (args.tasks or ",".join(TASKS)).split(",") if t]
    args.variants = [v for v in args.variants.split(",") if v]
    if not args.variants or set(args.variants) - set(VARIANTS):
        p.error(f"--variants {','.join(args.variants)}: choose from {','.join(VARIANTS)}")
    args.max_frames = args.max_frames or 60
    args.overrides = list(preset.get("overrides", [])) + list(args.overrides)
    args.out = args.out.resolve()
    args.argv = list(sys.argv[1:] if argv is None else argv)  # for the side jobs of a whole run (bench_policy again)
    return args


def child_env(threads: int) -> dict:
    """The environment of a worker process limited to ``threads`` threads (OpenMP, MKL, OpenBLAS, torch)."""
    n = str(max(1, threads))
    return {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "osmesa"), "OMP_NUM_THREADS": n,
            "MKL_NUM_THREADS": n, "OPENBLAS_NUM_THREADS": n, "PYTHONPATH": str(REPO)}


def run_graph(jobs: dict, after: dict | None = None, slots: int | None = None, progress=None,
              poll: float = 2.0) -> None:
    """Run the named jobs ``{name: (cmd, env, log)}``, at most ``slots`` at a time (default: all), each once every job
    it comes ``after`` (``{name: [names]}``) has succeeded; of the jobs ready when a slot frees, the first in
    ``jobs``' order starts (the order is the priority). ``progress()`` is polled meanwhile; output goes to each job's
    log. The first failure stops everything and raises with the end of its log."""
    after = {name: list((after or {}).get(name, ())) for name in jobs}
    unknown = {d for deps in after.values() for d in deps} - set(jobs)
    if unknown:
        raise ValueError(f"jobs wait for unknown jobs {sorted(unknown)}")
    slots = max(1, slots or len(jobs))
    waiting, done, running = list(jobs), set(), {}  # running: name -> Popen

    def start_ready() -> None:
        for name in [n for n in waiting if set(after[n]) <= done]:
            if len(running) >= slots:
                return
            cmd, env, log = jobs[name]
            log.parent.mkdir(parents=True, exist_ok=True)
            running[name] = subprocess.Popen(cmd, env=env, cwd=REPO, stdout=log.open("a"), stderr=subprocess.STDOUT)
            waiting.remove(name)

    try:
        start_ready()
        while running:
            for name, proc in list(running.items()):
                if proc.poll() is None:
                    continue
                cmd, _, log = jobs[name]
                if proc.returncode:
                    tail = log.read_text(errors="replace")[-3000:]
                    raise SystemExit(f"failed ({proc.returncode}): {' '.join(map(str, cmd))}\n--- {log} (end) ---\n"
                                     f"{tail}")
                del running[name]
                done.add(name)
            start_ready()
            if progress:
                progress()
            if running:
                time.sleep(poll)
        if waiting:  # a cycle: nothing runs and something waits
            raise ValueError(f"jobs {waiting} wait for each other")
    finally:
        for proc in running.values():
            if proc.poll() is None:
                proc.terminate()


def run_all(jobs: list, progress=None, poll: float = 2.0) -> None:
    """Run the jobs at once: a job is ``(cmd, env, log)`` or a chain of them (a list), whose commands run one after
    another (the next when the previous succeeded). :func:`run_graph` with one slot per chain."""
    chains = [list(job) if isinstance(job, list) else [job] for job in jobs]
    named = {(i, k): job for i, chain in enumerate(chains) for k, job in enumerate(chain)}
    run_graph(named, {(i, k): [(i, k - 1)] for (i, k) in named if k}, len(chains), progress, poll)


# ----------------------------------------------------------------------------------------------------- data

def build_args(args: argparse.Namespace) -> list[str]:
    return [str(REPO / "tools" / "build_metaworld.py"), "--toy", "--out", str(args.out / "data"),
            "--config", str(STAGE1), "--episodes", str(args.episodes), "--val-episodes", str(args.val_episodes),
            "--tasks", ",".join(args.tasks), "--frames", str(args.frames),
            "--clips-per-episode", str(args.clips_per_episode), "--episodes-per-shard", "2"]


def build_commands(args: argparse.Namespace) -> list[tuple[list[str], dict, Path]]:
    """One builder per part (``--part i/n``, n = ``--jobs``), each single-threaded."""
    n = max(1, args.jobs)
    return [([PY, *build_args(args), "--part", f"{i}/{n}"], child_env(1), args.out / "logs" / f"build-{i}.log")
            for i in range(n)]


def units_total(args: argparse.Namespace) -> int:
    per_task = (args.episodes + 1) // 2 + (1 if args.val_episodes else 0)
    return per_task * len(args.tasks)


def build_data(args: argparse.Namespace) -> dict:
    from tqdm import tqdm

    data = args.out / "data"
    if not (data / "stats.json").is_file() or not (data / "report.json").is_file():
        bar = tqdm(total=units_total(args), desc="data (units)", unit="unit")
        def progress():
            bar.n = len(list((data / "reports").glob("*.json"))) if (data / "reports").is_dir() else 0
            bar.refresh()
        run_all(build_commands(args), progress)
        bar.close()
        if not (data / "stats.json").is_file():  # a finishing pass: every unit is done, it writes the totals
            run_all([([PY, *build_args(args)], child_env(args.jobs), args.out / "logs" / "build.log")])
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
    ablation = ["--config", str(ABLATION)] if variant == "no_affordance" else []
    common = [f"run.seed={args.seed}", *args.overrides]
    stage1 = args.out / variant / "stage1"
    stage2 = args.out / variant / "stage2"
    cmd1 = [PY, str(REPO / "launch" / "stage1.py"), "--config", str(STAGE1), "--config", str(layers["stage1"]),
            *ablation, f"run.dir={stage1}", *common]
    cmd2 = [PY, str(REPO / "launch" / "stage2.py"), "--config", str(STAGE2), "--config", str(layers["stage2"]),
            *ablation, f"run.dir={stage2}", f"run.init_from={stage1}", *common]
    if args.stage1_steps:
        cmd1.append(f"train.steps={args.stage1_steps}")
    if args.stage2_steps:
        cmd2.append(f"train.steps={args.stage2_steps}")
    if variant == "no_affordance":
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
    from awam_dist.distributed.checkpoint import step_name
    from awam_dist.distributed.verify import completeness_problem

    return completeness_problem(run_dir / "checkpoints" / step_name(steps)) is None


def config_of(cmd: list[str]):
    """The config that a launcher command trains with (its --config layers and overrides)."""
    from awam_dist.config import load_config

    configs = [cmd[i + 1] for i, a in enumerate(cmd) if a == "--config"]
    overrides = [a for a in cmd if "=" in a and not a.startswith("-")]
    return load_config(configs, overrides)


def steps_of(cmd: list[str]) -> int:
    return config_of(cmd).train.steps


def training_threads(args: argparse.Namespace) -> int:
    return args.threads or max(1, args.jobs // len(args.variants))


def train(args: argparse.Namespace) -> None:
    """Both variants at once, Stage I -> Stage II each, a process per stage with ``training_threads``; in a whole
    run, each variant's evaluation jobs after its Stage II."""
    from tqdm import tqdm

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
                jobs[name] = (cmd, child_env(threads), args.out / "logs" / f"{name}.log")
                after[name] = [f"{v}-stage1"] if stage and f"{v}-stage1" in jobs else []
    if args.only is None:
        # a whole run then evaluates each variant on the cores the other's longer training leaves idle: its closed
        # loop, one job per task, and its open loop; then the ridge policies' closed loops, after the variant that
        # trains for the fewest updates. Of the jobs ready, the full model's come first: they end the run.
        for v in args.variants:
            trained = [f"{v}-stage2"] if f"{v}-stage2" in jobs else []
            for name, job in eval_jobs(args, v, every=bool(trained)).items():
                jobs[name], after[name] = job, trained
            name = f"{v}-open-loop"
            jobs[name] = (side_command(args, "open-loop", v), child_env(1), args.out / "logs" / f"{name}.log")
            after[name] = trained
        first = min(args.variants, key=lambda v: sum(totals[v]))
        jobs["ridges"] = (side_command(args, "ridges"), child_env(1), args.out / "logs" / "ridges.log")
        after["ridges"] = [n for n in jobs if n.startswith(f"{first}-") and n != "ridges"]
        print(f"training {', '.join(args.variants)}; each is evaluated after its training, and the ridge policies "
              f"after {first}'s; logs in {args.out / 'logs'}")
    run_graph(jobs, after, args.jobs, progress)
    for bar in bars.values():
        bar.close()


def side_command(args: argparse.Namespace, step: str, variant: str | None = None) -> list[str]:
    """This benchmark's command line again for one evaluation step (``--only ridges`` or ``--only open-loop``)."""
    return [PY, str(Path(__file__).resolve()), *args.argv, "--out", str(args.out), "--only", step,
            *(["--variants", variant] if variant else [])]  # the later flags win; the job runs in the repository


# ----------------------------------------------------------------------------------------------------- open loop

def task_of(sample: dict) -> str:
    return str(sample["meta"]["task"])


def clip_sets(cfg, args: argparse.Namespace) -> dict[str, list[dict]]:
    """Normalised robot clips: 'fit' (every training clip: the baselines' fit), 'train' (the first
    ``--open-loop-clips`` of them, scored), 'val' (every held-out clip)."""
    from awam_dist.data.shards import read_samples

    data = args.out / "data"
    stats = [str(data / "stats.json")]
    robot = [{"name": "r", "kind": "robot", "shards": [str(data / "robot" / "*.tar")]}]
    val = [{"name": "v", "kind": "robot", "shards": [str(data / "val" / "robot" / "*.tar")]}]
    fit = read_samples(robot, "robot", cfg.model, 10 ** 9, stats)
    # spread the scored training clips over every task: every k-th clip in sorted order
    k = max(1, len(fit) // max(1, args.open_loop_clips))
    return {"fit": fit, "train": fit[::k][: args.open_loop_clips], "val": read_samples(val, "robot", cfg.model, 10 ** 9,
                                                                                         stats)}


def feature_rows(states: np.ndarray, names: list[str], tasks: list[str], latents: np.ndarray | None = None
                 ) -> np.ndarray:
    """[flattened latents, normalised state, one-hot task, 1] per row; ``latents`` [N, C, S, h, w] (the slots to
    read) or None."""
    parts = [np.asarray(states, np.float64), np.eye(len(tasks))[[tasks.index(n) for n in names]],
             np.ones((len(names), 1))]
    if latents is not None:
        parts.insert(0, np.asarray(latents, np.float64).reshape(len(names), -1))
    return np.concatenate(parts, axis=1)


def features(samples: list[dict], tasks: list[str], history: int = 0) -> np.ndarray:
    """:func:`feature_rows` of stored clips, with the first ``history`` latent slots of their RGB when > 0."""
    latents = np.stack([s["rgb"][:, :history].float().numpy() for s in samples]) if history else None
    return feature_rows(np.stack([s["state"].numpy() for s in samples]), [task_of(s) for s in samples], tasks,
                        latents)


def actions(samples: list[dict]) -> np.ndarray:
    return np.stack([s["action"].numpy() for s in samples])  # [N, T_A, d_A], normalised


def episode_folds(samples: list[dict], folds: int) -> np.ndarray:
    """A fold index per clip, whole episodes per fold (clips of one episode share frames); with fewer episodes than
    ``folds``, one fold per episode."""
    names = [str(s["meta"].get("episode", i)) for i, s in enumerate(samples)]
    order = {name: i % folds for i, name in enumerate(sorted(set(names)))}
    return np.array([order[n] for n in names])


class Ridge:
    """Ridge regression of the normalised chunk on :func:`features` (the bias unpenalised): on [state, task], or with
    ``history`` > 0 also on the history RGB latents, the model's own visual input (a linear policy on the same
    inputs). ``lam`` None chooses the penalty from RIDGE_LAMBDAS by cross-validation over the training episodes (with
    a single episode there is nothing to hold out, and it takes 1). With ``cache`` (a folder) the fit is kept there
    as ``FIT_KEY.npz`` and read back by the next process that fits the same inputs (a whole run's side job and its
    report), so both use the same weights."""

    def __init__(self, samples: list[dict], tasks: list[str], lam: float | None = None, history: int = 0,
                 cache: Path | None = None):
        x, y = features(samples, tasks, history), actions(samples)
        self.tasks, self.shape, self.history = tasks, y.shape[1:], history
        y = y.reshape(len(y), -1)
        folds = episode_folds(samples, RIDGE_FOLDS)
        # what the fit depends on, exactly (the weights themselves differ in rounding with the BLAS thread count)
        digest = hashlib.sha256(np.ascontiguousarray(x).tobytes() + np.ascontiguousarray(y).tobytes() +
                                folds.tobytes())
        digest.update(json.dumps([tasks, history, lam, RIDGE_LAMBDAS]).encode())
        self.fit_key = digest.hexdigest()[:16]
        kept = cache / f"{self.fit_key}.npz" if cache is not None else None
        if kept is not None and kept.is_file():
            with np.load(kept, allow_pickle=False) as saved:
                self.lam, self.w = float(saved["lam"]), saved["w"]
            return
        present = np.unique(folds)  # fewer episodes than folds: the empty folds score nothing
        if lam is None and len(present) < 2:
            lam = 1.0  # one episode: nothing to hold out
        if lam is None:
            errors = {}
            for candidate in RIDGE_LAMBDAS:
                errors[candidate] = np.mean([np.mean((x[folds == k] @ self.solve(x[folds != k], y[folds != k],
                                                                                 candidate) - y[folds == k]) ** 2)
                                             for k in present])
            lam = min(errors, key=errors.get)
        self.lam = lam
        self.w = self.solve(x, y, lam)
        if kept is not None:  # a new file, renamed into place: a hard-linked copy of the data set keeps its own
            from awam_dist.files import write_bytes_atomically

            kept.parent.mkdir(parents=True, exist_ok=True)
            buffer = io.BytesIO()
            np.savez(buffer, lam=np.float64(lam), w=self.w)
            write_bytes_atomically(kept, buffer.getvalue())

    @staticmethod
    def solve(x: np.ndarray, y: np.ndarray, lam: float) -> np.ndarray:
        penalty = lam * np.eye(x.shape[1])
        penalty[-1, -1] = 0.0
        return np.linalg.solve(x.T @ x + penalty, x.T @ y)

    def predict(self, samples: list[dict]) -> np.ndarray:
        return (features(samples, self.tasks, self.history) @ self.w).reshape(-1, *self.shape)

    def predict_one(self, state: np.ndarray, task: str, latents: np.ndarray | None = None) -> np.ndarray:
        """The chunk for one observation: normalised state, task and (with ``history``) RGB latents [C, S, h, w]."""
        read = np.asarray(latents)[None, :, :self.history] if self.history else None
        return (feature_rows(np.asarray(state)[None], [task], self.tasks, read) @ self.w).reshape(self.shape)


def task_means(samples: list[dict], tasks: list[str]) -> dict[str, np.ndarray]:
    y = actions(samples)
    return {t: y[[task_of(s) == t for s in samples]].mean(axis=0) for t in tasks}


def mean_fields(samples: list[dict], tasks: list[str]) -> dict[str, np.ndarray]:
    """Per task and future frame, the mean training field over clips where that frame has a field."""
    out = {}
    for t in tasks:
        rows = [s for s in samples if task_of(s) == t and "afd" in s]
        fields = np.stack([s["afd"].numpy() for s in rows])  # [N, T, H, W]
        valid = np.stack([np.asarray(s["meta"].get("afd_valid", [True] * fields.shape[1]), bool) for s in rows])
        weight = valid[..., None, None].astype(np.float64)
        out[t] = (fields * weight).sum(0) / np.maximum(weight.sum(0), 1.0)
    return out


def peak_error(predicted: np.ndarray, target: np.ndarray, valid) -> list[float]:
    """Pixel distances between the argmax of the predicted and the target field, per frame with a field."""
    errors = []
    for p, t, ok in zip(predicted, target, valid):
        if not ok or t.max() <= 0:
            continue
        pr, pc = np.unravel_index(np.argmax(p), p.shape)
        tr, tc = np.unravel_index(np.argmax(t), t.shape)
        errors.append(float(np.hypot(pr - tr, pc - tc)))
    return errors


def predict_clips(policy, samples: list[dict], seed: int = 0, batch: int = 8):
    """The policy's sampler on stored clips (history latents, text, state): normalised chunks and fields."""
    import torch

    from awam_dist.data.batches import collate
    from awam_dist.infer.sampler import generate

    chunks, fields = [], []
    h = policy.cfg.model.history_slots
    for start in range(0, len(samples), batch):
        part = collate([{k: v for k, v in s.items() if k in ("rgb", "text", "state")} for s in
                        samples[start:start + batch]], "cpu")
        generator = torch.Generator("cpu").manual_seed(seed + start)
        out = generate(policy.model, part["rgb"][:, :, :h], part["text"], part.get("text_mask"), part["state"],
                       policy.sampler, generator)
        chunks.append(out.action.float().numpy())
        if out.fields is not None:
            fields.append(out.fields.float().numpy())
    return np.concatenate(chunks), (np.concatenate(fields) if fields else None)


def peak_summary(errors: list[float]) -> dict:
    """The mean peak error (the issue's figure) and the median: a flat predicted field puts its argmax anywhere,
    often on the border, and such frames dominate the mean while the median shows where the peaks usually land."""
    if not errors:
        return {"afd_peak_error_px": None}
    return {"afd_peak_error_px": float(np.mean(errors)), "afd_peak_error_median_px": float(np.median(errors))}


def afd_scores(samples: list[dict], predicted) -> dict:
    """The peak errors of predicted fields (``predicted``: one [T, H, W] array per sample, in order) on the
    samples' frames with a field: :func:`peak_summary` of them all, and per task the mean error
    (``afd_peak_error_tasks_px``) and the number of frames scored (``afd_frames_tasks``): a task with few
    frames with a field and large errors (button-press: the gripper covers the button) moves the mean a lot."""
    errors, by_task = [], {}
    for s, f in zip(samples, predicted):
        if "afd" in s:
            sample_errors = peak_error(f, s["afd"].numpy(), s["meta"].get("afd_valid", [True] * len(f)))
            errors += sample_errors
            by_task.setdefault(task_of(s), []).extend(sample_errors)
    summary = peak_summary(errors)
    summary["afd_peak_error_tasks_px"] = {t: float(np.mean(e)) if e else None for t, e in by_task.items()}
    summary["afd_frames_tasks"] = {t: len(e) for t, e in by_task.items()}
    return summary


def codec_peak_error(codec, samples: list[dict], batch: int = 32) -> float | None:
    """The afd peak error of the trained codec's own reconstruction of the targets: the floor that the predicted
    World's afd (decoded by the same codec) can reach."""
    import torch

    reconstructions, dtype = [], next(codec.parameters()).dtype
    with torch.inference_mode():
        for start in range(0, len(samples), batch):
            part = torch.stack([s["afd"] for s in samples[start:start + batch]]).to(dtype)
            reconstructions += list(codec.decode(codec.encode(part)).float().numpy())
    return afd_scores(samples, reconstructions)["afd_peak_error_px"]


def mse(predicted: np.ndarray, target: np.ndarray) -> float:
    return float(np.mean((np.asarray(predicted) - target) ** 2))


def baselines_open_loop(clips: dict, ridges: dict[str, Ridge], means: dict, fields_mean: dict) -> dict:
    """The trivial answers' action MSE (zeros, the per-task mean, the ridges) per split, and the per-task mean
    field's afd peak error on the held-out clips."""
    out = {"zero": {}, "task_mean": {}, **{name: {"lambda": ridge.lam} for name, ridge in ridges.items()}}
    for split in ("train", "val"):
        y = actions(clips[split])
        out["zero"][split] = mse(0.0, y)
        out["task_mean"][split] = mse(np.stack([means[task_of(s)] for s in clips[split]]), y)
        for name, ridge in ridges.items():
            out[name][split] = mse(ridge.predict(clips[split]), y)
    out["task_mean"].update(afd_scores(clips["val"], [fields_mean[task_of(s)] for s in clips["val"]]))
    return out


def variant_open_loop(args: argparse.Namespace, clips: dict, variant: str) -> dict:
    """The trained variant's action MSE per split, its predicted afd peak error and its codec's floor."""
    from dataclasses import replace

    from tqdm import tqdm

    from awam_dist.infer.policy import load_policy
    from awam_dist.infer.sampler import sampler_overrides

    policy = load_policy(args.out / variant / "stage2")
    policy.sampler = replace(policy.sampler, **sampler_overrides(args))
    val, row = clips["val"], {}
    bar = tqdm(total=len(clips["train"]) + len(val), desc=f"open loop {variant}", unit="clip")
    for split in ("train", "val"):
        chunks, fields = predict_clips(policy, clips[split])
        row[split] = mse(chunks, actions(clips[split]))
        bar.update(len(clips[split]))
        if split == "val" and fields is not None:
            row.update(afd_scores(val, fields))
    bar.close()
    if policy.model.codec is not None:
        row["codec_peak_error_px"] = codec_peak_error(policy.model.codec, [s for s in val if "afd" in s])
    return row


OPEN_LOOP = "open_loop.json"  # under OUT/VARIANT: its open loop, with what it scored
OPEN_LOOP_SCORES = 2  # what variant_open_loop computes (2: afd peak errors by task); a saved row of another is stale


def open_loop_key(args: argparse.Namespace, clips: dict, variant: str) -> dict:
    """What a variant's open loop depends on: its newest Stage II checkpoint, the sampler options, the clips, and
    what it scores."""
    from awam_dist.infer.sampler import sampler_overrides

    latest = args.out / variant / "stage2" / "checkpoints" / "latest"
    return {"checkpoint": latest.read_text().strip() if latest.is_file() else None,
            "sampler": sampler_overrides(args), "clips": {k: len(clips[k]) for k in ("train", "val")},
            "scores": OPEN_LOOP_SCORES}


def scored_open_loop(args: argparse.Namespace, clips: dict, variant: str) -> dict:
    """The variant's open loop, from OUT/VARIANT/open_loop.json when that scored the same checkpoint (and was written
    after it) with the same sampler options and clips, otherwise computed here and written there."""
    from awam_dist.files import write_text_atomically

    path, key = args.out / variant / OPEN_LOOP, open_loop_key(args, clips, variant)
    if written_after_checkpoint(args, variant, path):
        saved = json.loads(path.read_text())
        if saved.get("key") == key:
            return saved["row"]
    row = variant_open_loop(args, clips, variant)
    write_text_atomically(path, json.dumps({"key": key, "row": row}, indent=1))
    return row


def open_loop(args: argparse.Namespace, clips: dict, ridges: dict[str, Ridge], means: dict, fields_mean: dict) -> dict:
    out = baselines_open_loop(clips, ridges, means, fields_mean)
    for variant in args.variants:
        out[variant] = scored_open_loop(args, clips, variant)
    return out


# ----------------------------------------------------------------------------------------------------- closed loop

def task_result(args: argparse.Namespace, variant: str, task: str) -> Path:
    """Where the variant's closed loop on one task lands (OUT/VARIANT/eval.json merges them)."""
    return args.out / variant / "eval" / f"{task}.json"


def eval_command(args: argparse.Namespace, variant: str, task: str) -> list[str]:
    """tools/eval_metaworld.py on one task: the tasks' episodes run as separate jobs, two at a time on two cores
    (each episode's placement and sampler seed depend on its task and index only, so the split changes nothing)."""
    from awam_dist.infer.sampler import sampler_overrides  # the options given: --world/action/refine-steps

    cmd = [PY, str(REPO / "tools" / "eval_metaworld.py"), "--checkpoint", str(args.out / variant / "stage2"),
           "--data", str(args.out / "data"), "--tasks", task, "--episodes", str(args.eval_episodes),
           "--seed", str(args.eval_seed), "--execute", str(args.execute), "--max-frames", str(args.max_frames),
           "--out", str(task_result(args, variant, task))]
    for key, value in sampler_overrides(args).items():
        cmd += [f"--{key.replace('_', '-')}", str(value)]
    return cmd


def ridge_closed_loop(args: argparse.Namespace, ridge: Ridge, name: str = "ridge") -> dict:
    """A ridge policy on the evaluation episodes, through eval_metaworld's episode loop and its settings; one on
    latents encodes the observed frames with the data set's frozen VAE, as the model's policy does."""
    import torch  # noqa: F401 (the statistics are tensors)
    from tqdm import tqdm

    from tools import eval_metaworld as ev

    from awam_dist.data.encoders import FrozenEncoders
    from awam_dist.data.stats import Normalizer, resolve_stats
    from awam_dist.data.sources.metaworld import RecordSettings

    cfg = model_config(args)
    moments = Normalizer(resolve_stats([str(args.out / "data" / "stats.json")]), cfg.model).moments()
    state_mean, state_std = [np.asarray(v, dtype=np.float64) for v in moments["state"]]
    action_mean, action_std = [np.asarray(v, dtype=np.float64) for v in moments["action"]]
    settings = ev.recorded_settings(RecordSettings(height=cfg.model.image_height, width=cfg.model.image_width),
                                    args.out / "data" / "build.json")
    encoders = FrozenEncoders.load(args.out / "data" / "encoders", cfg.model) if ridge.history else None
    rows = {}
    bar = tqdm(total=len(args.tasks) * args.eval_episodes, desc=f"closed loop {name}", unit="ep")
    for task in args.tasks:
        def act(frames, instruction, state, task=task):
            latents = encoders.encode_video(frames[None])[0] if encoders is not None else None
            chunk = ridge.predict_one((np.asarray(state, np.float64) - state_mean) / state_std, task, latents)
            return chunk * action_std + action_mean
        episodes = []
        for index in range(args.eval_episodes):
            episodes.append(ev.run_episode(task, index, args.eval_seed, act, settings, cfg.model.history_frames,
                                           args.max_frames, args.execute))
            bar.update(1)
        rows[task] = ev.rates(episodes)
    bar.close()
    wins = sum(r["successes"] for r in rows.values())
    total = sum(r["episodes"] for r in rows.values())
    closest = sum(r["closest_cm"] * r["episodes"] for r in rows.values()) / total
    return {"tasks": rows, "overall": {"successes": wins, "episodes": total, "rate": wins / total,
                                       "closest_cm": round(closest, 2)}}


def written_after_checkpoint(args: argparse.Namespace, variant: str, result: Path) -> bool:
    """Whether ``result`` exists and was written after the variant's newest Stage II checkpoint."""
    latest = args.out / variant / "stage2" / "checkpoints" / "latest"
    return result.is_file() and latest.is_file() and result.stat().st_mtime >= latest.stat().st_mtime


def evaluated(args: argparse.Namespace, variant: str, task: str) -> bool:
    """Whether the variant's closed loop on ``task`` scores its newest Stage II checkpoint (it was written after it)
    with the episodes, settings and sampler options given here."""
    from awam_dist.infer.sampler import sampler_overrides

    result = task_result(args, variant, task)
    if not written_after_checkpoint(args, variant, result):
        return False
    report = json.loads(result.read_text())
    sampler = report.get("sampler") or {}
    settings = {"seed": args.eval_seed, "episodes_per_task": args.eval_episodes, "execute": args.execute,
                "max_frames": args.max_frames}
    return (list(report.get("tasks", {})) == [task] and all(report.get(k) == v for k, v in settings.items())
            and all(sampler.get(key) == value for key, value in sampler_overrides(args).items()))


def eval_jobs(args: argparse.Namespace, variant: str, every: bool = False) -> dict:
    """The variant's closed-loop jobs still to run (``every``: all, for a checkpoint still to be trained), one per
    task, single-threaded: ``{name: (cmd, env, log)}``."""
    return {f"{variant}-eval-{task}": (eval_command(args, variant, task), child_env(1),
                                       args.out / "logs" / f"{variant}-eval-{task}.log")
            for task in args.tasks if every or not evaluated(args, variant, task)}


RIDGE_SCORES = "ridge_closed_loop.json"  # under OUT/data: the ridge policies' closed loops, by ridge_key


def ridge_key(args: argparse.Namespace, ridge: Ridge, name: str) -> str:
    """What a ridge policy's closed loop depends on: its fit (``Ridge.fit_key``) and the evaluation settings."""
    digest = hashlib.sha256(json.dumps([ridge.fit_key, name, list(args.tasks), args.eval_episodes, args.eval_seed,
                                        args.execute, args.max_frames,
                                        [o for o in args.overrides if o.startswith("model.")]]).encode())
    return digest.hexdigest()[:16]


def scored_ridges(args: argparse.Namespace, ridges: dict[str, Ridge]) -> dict:
    """The ridge policies' closed loops, each run once per data set and settings (about 10 minutes for the two on
    the default benchmark): a lever study on a copy of the data set reuses them. The file is replaced, never
    written in place, so that a hard-linked copy of the data set (``cp -al``) keeps its own."""
    from awam_dist.files import write_text_atomically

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
    from tools.eval_metaworld import merge_reports

    from awam_dist.files import write_text_atomically

    todo = {name: job for v in args.variants for name, job in eval_jobs(args, v).items()}
    print(f"closed loop: {len(args.variants)} policies x {len(args.tasks)} tasks x {args.eval_episodes} episodes "
          f"(seeds from {args.eval_seed}; {len(args.variants) * len(args.tasks) - len(todo)} of the policy-task runs "
          f"already scored); logs in {args.out / 'logs'}")
    run_graph(todo, slots=args.jobs)
    out = {}
    for v in args.variants:
        out[v] = merge_reports([json.loads(task_result(args, v, t).read_text()) for t in args.tasks])
        write_text_atomically(args.out / v / "eval.json", json.dumps(out[v], indent=1))
    return {**out, **scored_ridges(args, ridges)}


# ----------------------------------------------------------------------------------------------------- report

def rate(row: dict) -> float:
    return float(row["rate"])


def closest(row: dict) -> float | None:
    """The mean closest approach (cm) of a closed-loop row (None in an eval.json from before it was measured)."""
    return row.get("closest_cm")


def make_report(args: argparse.Namespace, ol: dict, cl: dict, seconds: float) -> dict:
    report = {}
    for variant in args.variants:
        row = {"val_mse": ol[variant]["val"], "train_mse": ol[variant]["train"],
               "success": rate(cl[variant]["overall"]["policy"]),
               "tasks": {t: rate(r["policy"]) for t, r in cl[variant]["tasks"].items()},
               "closest_cm": closest(cl[variant]["overall"]["policy"]),
               "tasks_closest_cm": {t: closest(r["policy"]) for t, r in cl[variant]["tasks"].items()}}
        row.update({k: v for k, v in ol[variant].items()
                    if (k.startswith("afd_") or k == "codec_peak_error_px") and v is not None})
        report[variant] = row
    scripted = cl[args.variants[0]]  # every eval_metaworld run scores the scripted expert on the same episodes
    report.update({
        **{name: {"val_mse": ol[name]["val"], "train_mse": ol[name]["train"], "lambda": ol[name].get("lambda"),
                  "success": rate(cl[name]["overall"]),
                  "tasks": {t: rate(r) for t, r in cl[name]["tasks"].items()},
                  "closest_cm": closest(cl[name]["overall"]),
                  "tasks_closest_cm": {t: closest(r) for t, r in cl[name]["tasks"].items()}}
           for name in RIDGES},
        "task_mean": {"val_mse": ol["task_mean"]["val"], "train_mse": ol["task_mean"]["train"],
                      **{k: v for k, v in ol["task_mean"].items() if k.startswith("afd_")}},
        "zero": {"val_mse": ol["zero"]["val"], "train_mse": ol["zero"]["train"]},
        "scripted": {"success": rate(scripted["overall"]["scripted"]),
                     "tasks": {t: rate(r["scripted"]) for t, r in scripted["tasks"].items()},
                     "closest_cm": closest(scripted["overall"]["scripted"]),
                     "tasks_closest_cm": {t: closest(r["scripted"]) for t, r in scripted["tasks"].items()}},
        "task_list": list(args.tasks), "seconds": round(seconds, 1),
        "settings": {"preset": args.preset, "episodes": args.episodes, "val_episodes": args.val_episodes,
                     "frames": args.frames, "clips_per_episode": args.clips_per_episode,
                     "eval_episodes": args.eval_episodes, "eval_seed": args.eval_seed, "execute": args.execute,
                     "max_frames": args.max_frames, "sampler": scripted.get("sampler"), "training_seeds": [args.seed],
                     "variants": list(args.variants), "training_threads": training_threads(args),
                     "overrides": args.overrides,
                     "clips": {k: len(v) for k, v in ol.get("clips", {}).items()}},
    })
    return report


def table(report: dict) -> str:
    def f(v, fmt="{:.3f}"):
        return "-" if v is None else fmt.format(v)

    def afd(r):
        median = r.get("afd_peak_error_median_px")
        return f(r.get("afd_peak_error_px"), "{:.2f}") + ("" if median is None else f" (median {median:.1f})")

    tasks = report["task_list"]
    head = ["", "train MSE", "held-out MSE", "afd peak err (px): mean (median)", "success", *tasks, "closest (cm)"]
    rows = []
    for name in (*[v for v in VARIANTS if v in report], *[r for r in RIDGES if r in report], "task_mean", "zero",
                 "scripted"):
        r = report[name]
        rows.append([name, f(r.get("train_mse")), f(r.get("val_mse")), afd(r),
                     f(r.get("success"), "{:.2f}"), *[f(r.get("tasks", {}).get(t), "{:.2f}") for t in tasks],
                     f(r.get("closest_cm"), "{:.1f}")])
    widths = [max(len(str(row[i])) for row in [head, *rows]) for i in range(len(head))]
    lines = ["| " + " | ".join(str(c).ljust(w) for c, w in zip(head, widths)) + " |",
             "|" + "|".join("-" * (w + 2) for w in widths) + "|"]
    lines += ["| " + " | ".join(str(c).ljust(w) for c, w in zip(row, widths)) + " |" for row in rows]
    codec = report.get("full", {}).get("codec_peak_error_px")
    if codec is not None:
        lines.append(f"afd codec's own reconstruction of the held-out fields: {codec:.2f} px (the floor for the "
                     "predicted World's afd)")
    by_task = report.get("full", {}).get("afd_peak_error_tasks_px")
    if by_task:
        mean_field = report["task_mean"].get("afd_peak_error_tasks_px", {})
        frames = report["full"].get("afd_frames_tasks", {})
        lines.append("afd peak error by task (px), full / per-task mean field (held-out frames with a field): " +
                     ", ".join(f"{t} {f(by_task.get(t), '{:.1f}')} / {f(mean_field.get(t), '{:.1f}')} "
                               f"({frames.get(t, 0)})" for t in tasks))
    return "\n".join(lines)


def plot(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = report["task_list"]
    who = ([(v, v) for v in VARIANTS if v in report] + [(r, label) for r, (label, _) in RIDGES.items() if r in report]
           + [("scripted", "scripted expert")])
    fig, axes = plt.subplots(1, 3, figsize=(14, 4), gridspec_kw={"width_ratios": [3, 1.3, 1.6]})
    x = np.arange(len(tasks) + 1)
    width = 0.8 / len(who)
    for i, (key, label) in enumerate(who):
        values = [report[key]["tasks"].get(t, 0.0) for t in tasks] + [report[key]["success"]]
        axes[0].bar(x + (i - (len(who) - 1) / 2) * width, values, width, label=label)
    axes[0].set_xticks(x, [*tasks, "mean"], fontsize=8)
    axes[0].set_ylim(0, 1.05)
    axes[0].set_ylabel("closed-loop success")
    axes[0].legend(fontsize=7)
    names = [v for v in VARIANTS if v in report] + [r for r in RIDGES if r in report] + ["task_mean", "zero"]
    axes[1].bar(names, [report[n]["val_mse"] for n in names], color="tab:gray")
    axes[1].set_title("held-out action MSE (normalised)", fontsize=9)
    axes[1].tick_params(axis="x", labelrotation=45, labelsize=7)
    full, mean_field = report.get("full", {}), report["task_mean"]
    groups = [*tasks, "all"] if full.get("afd_peak_error_tasks_px") else ["all"]

    def afd_of(row: dict) -> list[float]:
        per_task = row.get("afd_peak_error_tasks_px") or {}
        return [(per_task.get(g) if g != "all" else row.get("afd_peak_error_px")) or 0.0 for g in groups]

    x = np.arange(len(groups))
    axes[2].bar(x - 0.2, afd_of(full), 0.4, label="full", color="tab:olive")
    axes[2].bar(x + 0.2, afd_of(mean_field), 0.4, label="per-task mean field", color="tab:gray")
    if full.get("codec_peak_error_px") is not None:
        axes[2].axhline(full["codec_peak_error_px"], color="k", linestyle="--", linewidth=0.8,
                        label="codec reconstruction")
    axes[2].set_xticks(x, [g.removesuffix("-v3") for g in groups], fontsize=7, rotation=30)
    axes[2].set_title("afd peak error (px), held-out", fontsize=9)
    axes[2].legend(fontsize=6)
    fig.suptitle(f"policy benchmark: {report['settings']['eval_episodes']} episodes per task, "
                 f"{report['seconds'] / 60:.0f} min", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def model_config(args: argparse.Namespace):
    """The Stage I config with the ``model.`` overrides: the shapes and statistics the evaluation reads clips with."""
    from awam_dist.config import load_config

    return load_config([str(STAGE1)], [o for o in args.overrides if o.startswith("model.")])


def fitted_ridges(cfg, args: argparse.Namespace, clips: dict) -> dict[str, Ridge]:
    return {name: Ridge(clips["fit"], list(args.tasks), history=cfg.model.history_slots if latents else 0,
                        cache=args.out / "data" / "ridges") for name, (_, latents) in RIDGES.items()}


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
    cfg = model_config(args)
    clips = clip_sets(cfg, args)
    ridges = fitted_ridges(cfg, args, clips)
    ol = open_loop(args, clips, ridges, task_means(clips["fit"], list(args.tasks)),
                   mean_fields(clips["fit"], list(args.tasks)))
    ol["clips"] = {k: v for k, v in clips.items()}
    cl = closed_loop(args, ridges)
    report = make_report(args, ol, cl, time.perf_counter() - start)
    (args.out / "report.json").write_text(json.dumps(report, indent=1))
    plot(report, args.out / "bench.png")
    return report


def main(argv=None) -> dict | None:
    args = parse(argv)
    start = time.perf_counter()
    args.out.mkdir(parents=True, exist_ok=True)
    if args.only in (None, "data"):
        build_data(args)
    if args.only in (None, "train"):
        train(args)
    if args.only in ("ridges", "open-loop"):
        evaluate_side(args)
        return None
    if args.only in (None, "eval"):
        report = evaluate(args, start)
        print(table(report))
        print(f"wrote {args.out / 'report.json'} and {args.out / 'bench.png'} ({report['seconds'] / 60:.1f} min"
              f"{'' if args.only is None else ', this stage only'})")
        return report
    return None


if __name__ == "__main__":
    main()
