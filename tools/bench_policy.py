"""The policy benchmark (`make bench-policy`): build a MetaWorld data set, train the CPU-scale model and its three
ablations of the paper's human x affordance table (no_human, no_human_no_affordance, no_affordance) through Stage I
and Stage II, and compare them with simple baselines, open and closed loop.

    python tools/bench_policy.py --out runs/bench-policy            # the benchmark (about 75 minutes on 2 idle cores)
    python tools/bench_policy.py --quick                            # a whole run's smoke check (about 10 minutes)
    python tools/bench_policy.py --out /tmp/bp --preset tiny        # the same pipeline in about a minute (tests)
    python tools/bench_policy.py --out runs/bench-policy --only eval --world-steps 10 --action-steps 10
    python tools/bench_policy.py --split test    # the chosen setting on test, once;  --overfit: does it learn?
    python tools/bench_policy.py --variants full,no_affordance --human-only-tasks '' --human-only-episodes 0
                                                                    # the two-variant recipe of earlier rounds

``--overfit`` trains the full model on 2 episodes per task (8 over the 4 tasks) and replays exactly those
placements in closed loop (the ``train`` split at the builder's seed): the report's last line says what share
of the scripted expert's successes the policy reached, against a target of 90%. Below it the training path
has a defect; no lever is worth measuring before it is found.

Every stage reuses the project's tools and resumes where it stopped (rerun the same command):

1. **Data** (``OUT/data``): tools/build_metaworld.py (``--toy``) with the frozen ImageNet EfficientNet-Lite0 as the
   video encoder (``--frame-encoder``; ``none``: the tiny random VAE) and a tiny random text encoder, at the shapes
   of configs/stage1_small.yaml, ``--episodes`` training and ``--val-episodes`` held-out episodes of
   ``--frames`` frames (40: a clip's current frame can be 0-27, the whole task) per task of ``--tasks``,
   robot clips from one camera and action-free "human" clips from another. A
   human-only task (``--human-only-tasks``, default button-press-v3) has human clips only, and each robot task
   ``--human-only-episodes`` (20) more training placements that only human clips cover. The build runs as ``--jobs``
   processes ``--part i/n`` with one thread each (``OMP_NUM_THREADS=1``: each builder's numpy/torch would
   otherwise start a thread per core and the parts oversubscribe the machine); finished shards are skipped,
   and a last pass without ``--part`` writes stats.json.
2. **Training** (``OUT/VARIANT/{stage1,stage2}``): launch/stage1.py then launch/stage2.py with
   configs/stage{1,2}_small.yaml, each ablation's layers of configs/ablations/ on them (benchmark_runs.VARIANT_LAYERS;
   no_affordance on both stages, the w/o Human layers on Stage I), the same batch, robot exposure and expert updates
   (the same budget: an ablation without codec skips the full model's codec-only calibration updates);
   ``OUT/data_stage{1,2}.yaml`` are the layers that point the configs at ``OUT/data``. The variants
   train side by side, one single-process job per stage with ``--threads`` (default ``--jobs // variants``, at
   least 1)
   threads (a variant starts its Stage II when its own Stage I is done, and in a whole run its evaluation
   jobs when its Stage II is done; at most ``--jobs`` jobs run at a time, the full model's first when several
   are ready, since its longer training ends the run). A finished run (a complete checkpoint of its last step)
   is not launched again. ``--variants full`` trains one variant (a lever study).
3. **Evaluation**: open loop on the training clips (the first ``--open-loop-clips``) and on every
   held-out clip (with ``--split test``: 3 clips of each of 10 sealed test episodes per robot task, which the
   first ``--split test`` adds to ``OUT/data/test``; no choice reads them), the paper's sampler (35 + 35 + 8
   steps unless ``--world-steps/--action-steps/--refine-steps`` say fewer; the defaults come from the config's
   ``sampler``) from a fixed seed, except that the chunk's flow starts from zero noise (the bench and quick
   presets' ``--action-noise 0``, chosen on dev; ``--action-noise 1`` is the paper's draw):
   action MSE in normalised units beside four baselines fitted on the training clips only (zeros, the
   per-task mean chunk, and two ridge regressions of the chunk: ``ridge`` on [state, one-hot task, 1] and
   ``ridge_latents`` on the same plus the flattened history RGB latents, the model's own visual input; each
   penalty chosen from ``RIDGE_LAMBDAS`` by cross-validation over training episodes), and the afd peak
   error of the predicted World (pixels between the argmax of the predicted and the target field, over
   held-out robot clips' frames with a field) beside the per-task mean training field. Closed loop:
   tools/eval_metaworld.py per trained variant and task, single-threaded, ``--jobs`` at a time (after its
   training, or here if its ``OUT/VARIANT/eval/TASK.json`` is older than its newest checkpoint or used other
   settings or sampler options; merged into ``OUT/VARIANT/eval.json``), ``--eval-episodes`` per task from
   ``--eval-seed`` (1000) of the ``--split`` placement split (``dev`` by default: every setting is chosen
   there; ``test`` reports a chosen one, once per reported number, into ``OUT/VARIANT/eval-test.json``,
   ``OUT/report-test.json`` and ``OUT/bench-test.png``; no dev or test placement is a training or held-out
   one, by construction, and an episode on a placement the training shards hold is refused), beside
   MetaWorld's scripted expert on the same episodes (from the same report) and both ridge policies (a
   chunk executed as the model's: ``--execute`` actions, then asked again; ``ridge_latents`` encodes the
   observed frames with the data set's VAE, as the policy does). The ridge policies are deterministic given
   the data set, so their closed loops run once per fit and evaluation settings and are kept in
   ``OUT/data/ridge_closed_loop.json`` (a lever study on a copy of the data set reuses them), their fits in
   ``OUT/data/ridges/FIT_KEY.npz`` (the side job and the report use the same weights). A variant's open
   loop is kept in ``OUT/VARIANT/open_loop.json`` with the checkpoint, sampler options and clips it scored. A
   whole run scores each variant's closed loop (a job per task) and open loop (``--only open-loop``) right
   after its training, and the ridge policies once the cheaper variant is trained (``--only ridges``, last in
   priority), on the core that the other variant's longer training leaves idle; what is left at the end is reading those
   files and the baselines' open loop.

The stages, baselines, metrics and report are awam_dist/eval/'s; this file is their command line. Writes
``OUT/report.json`` (MSE on normalised actions of held-out clips; rates with 95% Wilson intervals, ``success_ci``;
``paired``: the exact McNemar test of the full model against every other policy on the same episodes;
``closest_cm``: the gripper's mean closest approach to the task's point), ``OUT/bench.png`` and one table. One
training seed (``--seed``) per run; a second seed is another run (``--seed 1``, another ``--out``).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "osmesa")

from awam_dist.eval.benchmark import run  # noqa: E402
from awam_dist.eval.benchmark_runs import PRESETS, TASKS, VARIANTS, split_settings, split_suffix  # noqa: E402
from awam_dist.eval.report import table  # noqa: E402


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", type=Path)
    p.add_argument("--preset", choices=sorted(PRESETS), default="bench")
    p.add_argument("--quick", action="store_true", help="--preset quick: a whole run's smoke check, same code path "
                   "(about 10 minutes; default --out runs/bench-quick)")
    p.add_argument("--only", choices=("data", "train", "eval", "ridges", "open-loop"),
                   help="run one stage (the earlier ones must be done). ridges: score the ridge policies' closed "
                   "loops; open-loop: score the --variants open loop (what a whole run runs beside its training)")
    p.add_argument("--tasks", help=f"comma-separated MetaWorld v3 tasks (default {','.join(TASKS)})")
    p.add_argument("--episodes", type=int, help="training episodes per task")
    p.add_argument("--val-episodes", type=int, help="held-out episodes per task")
    p.add_argument("--frames", type=int, help="frames recorded per episode (a clip's current frame: 0 to frames - 13)")
    p.add_argument("--clips-per-episode", type=int)
    p.add_argument("--human-only-tasks", help="comma-separated tasks of --tasks that only human (action-free) "
                   "clips cover (default: the preset's, button-press-v3 for the human x affordance table; '' none)")
    p.add_argument("--human-only-episodes", type=int, help="per robot task, more training placements that only "
                   "human clips cover (default: the preset's, 20)")
    p.add_argument("--frame-encoder", choices=("efficientnet-lite0", "none"), help="the data's video encoder: "
                   "the frozen ImageNet EfficientNet-Lite0 (the bench and quick presets', chosen on dev: "
                   "docs/benchmarks.md, \"A frozen pretrained image encoder\"), or none: the tiny random VAE (the "
                   "runs before it)")
    p.add_argument("--stage1-steps", type=int, help="Stage I updates (default: configs/stage1_small.yaml)")
    p.add_argument("--stage2-steps", type=int, help="Stage II updates (default: the preset's; bench 2500, chosen on "
                   "dev: docs/benchmarks.md, \"Stage II 2.5 times as long\")")
    p.add_argument("--seed", type=int, default=0, help="training seed (run.seed)")
    p.add_argument("--open-loop-clips", type=int, help="training clips scored open loop (held-out: all)")
    p.add_argument("--eval-episodes", type=int, help="closed-loop episodes per task")
    p.add_argument("--eval-seed", type=int, default=1000, help="closed-loop placements (the builder uses 0)")
    p.add_argument("--first-episode", type=int, default=0, help="index of each task's first closed-loop episode: "
                   "--split test --first-episode 25 scores test placements that episodes 0-24 never hold (a test "
                   "split not read yet, where 0-24 were)")
    p.add_argument("--split", choices=("dev", "test"), default="dev",
                   help="closed-loop placements: dev chooses every setting; test reports, run once per number")
    p.add_argument("--overfit", action="store_true",
                   help="the overfit check: train on 2 episodes per task (--episodes) and replay exactly those "
                   "placements in closed loop (default --out runs/bench-overfit, --variants full)")
    p.add_argument("--execute", type=int, default=4, help="actions of each chunk executed before asking again")
    p.add_argument("--max-frames", type=int, help="frames per closed-loop episode (default 60)")
    p.add_argument("--world-steps", type=int, help="fewer sampler steps than the paper's 35 (documented option)")
    p.add_argument("--action-steps", type=int)
    p.add_argument("--refine-steps", type=int)
    p.add_argument("--action-noise", type=float, help="std of the chunk's starting noise (default: the config's "
                   "sampler.action_noise; 0: the deterministic flow, a documented option)")
    p.add_argument("--variants",
                   help=f"comma-separated of {','.join(VARIANTS)} (one variant: a lever study; default: all four, "
                   "the human x affordance table)")
    p.add_argument("--jobs", type=int, help="processes at a time (default 2: the cores of this machine)")
    p.add_argument("--threads", type=int, help="threads per training process (default jobs // variants). The count "
                   "changes the rounding, which after a Stage I acts like another seed: a one-variant lever study "
                   "compared with a run of both variants needs the same --threads (1 at the defaults)")
    p.add_argument("overrides", nargs="*", help="dotted.key=value overrides for both stages and variants")
    args = p.parse_args(argv)
    problem = split_settings(args)
    if problem:
        p.error(problem)
    preset = PRESETS[args.preset]
    preset_human_only = args.human_only_tasks is None
    for key, value in preset.items():
        if key != "overrides" and getattr(args, key, None) is None:
            setattr(args, key, value)
    args.tasks = [t for t in (args.tasks or ",".join(TASKS)).split(",") if t]
    args.human_only_tasks = [t for t in args.human_only_tasks.split(",") if t]
    if preset_human_only:  # the preset's human-only tasks, those of --tasks, while a robot task is left
        args.human_only_tasks = [t for t in args.human_only_tasks if t in args.tasks]
        if set(args.human_only_tasks) == set(args.tasks):
            args.human_only_tasks = []
    if set(args.human_only_tasks) - set(args.tasks):
        p.error(f"--human-only-tasks {','.join(args.human_only_tasks)} must be among --tasks")
    args.variants = [v for v in args.variants.split(",") if v]
    if not args.variants or set(args.variants) - set(VARIANTS):
        p.error(f"--variants {','.join(args.variants)}: choose from {','.join(VARIANTS)}")
    args.max_frames = args.max_frames or 60
    args.overrides = list(preset.get("overrides", [])) + list(args.overrides)
    args.out = args.out.resolve()
    args.argv = list(sys.argv[1:] if argv is None else argv)  # for the side jobs of a whole run (bench_policy again)
    return args


def main(argv=None) -> dict | None:
    args = parse(argv)
    report = run(args)
    if report is not None:
        print(table(report))
        suffix = split_suffix(args.split)
        print(f"wrote {args.out / f'report{suffix}.json'} and {args.out / f'bench{suffix}.png'} "
              f"({report['seconds'] / 60:.1f} min{'' if args.only is None else ', this stage only'})")
    return report


if __name__ == "__main__":
    main()
