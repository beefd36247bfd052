"""What the paper's validation costs against the training between two validations, from the FLOP count.

    python tools/val_budget.py --config configs/stage1_paper.yaml --world-size 64

Per rank, one validation scores (``data.val_clips`` + ``data.holdout`` x the corpus's clips) / world
size clips, one forward without gradient each (awam_dist/train/flops.py ``validation_flops``); the
training between two validations is ``log.val_every`` updates of the curriculum, each update's
micro-batches costed by their path (``micro_batch_flops``; the curriculum's random path draws are
the trainer's own, robot micro-batches weighed by ``data.robot_fraction``). The ratio assumes both run
at the same FLOP rate (a forward-only pass is not slower per FLOP than a trained one on the same
shapes) and that the corpus's human/robot split is ``--human-share``; the paper does not give its
clip counts, so the table lists several corpus sizes and the largest one that stays within
``log.val_time_budget``. The trainer measures the real share at run time (``val/time_frac`` in
metrics.jsonl, a warning over the budget). Validations inside codec calibration are left out of the
worst case: those updates train the codec alone, a tiny fraction of a World step.
"""

from __future__ import annotations

import argparse
import math

from awam_dist.config import load_config
from awam_dist.data.sampler import HUMAN, ROBOT
from awam_dist.train import schedule as curriculum
from awam_dist.train.flops import micro_batch_flops, validation_flops

SIZES = (250_000, 500_000, 1_000_000, 2_000_000, 4_000_000, 8_000_000)


def update_flops(cfg, step: int, text_tokens: int) -> float:
    """Expected training FLOPs of update ``step`` on one rank (robot micro-batches weighed by robot_fraction)."""
    plan = curriculum.step_plan(cfg.schedule, step)
    steps, _ = curriculum.predicted_world_schedule(cfg.schedule, cfg.sampler)
    b, accum, total = cfg.train.micro_batch_size, cfg.train.grad_accum, 0.0
    for micro in range(accum):
        for kind, share in ((ROBOT, cfg.data.robot_fraction), (HUMAN, 1.0 - cfg.data.robot_fraction)):
            if not share:
                continue
            mp = curriculum.micro_plan(cfg.schedule, plan, cfg.run.seed, step, micro, kind, b, accum,
                                       independent=cfg.model.streams.independent_pipeline)
            predicted = mp.predicted_samples if mp.path == curriculum.STAGE2 else (b if mp.predicted else 0)
            total += share * micro_batch_flops(cfg.model, mp.name, text_tokens, b, predicted, steps,
                                               world_trained="world" not in cfg.train.freeze)
    return total


def interval_flops(cfg, text_tokens: int) -> tuple[float, float]:
    """(fewest, mean) training FLOPs per rank between two validations, over the run's World-training intervals."""
    every, calibration = cfg.log.val_every, cfg.schedule.calibration_steps
    per_step = [update_flops(cfg, s, text_tokens) for s in range(cfg.train.steps)]
    intervals = [sum(per_step[s:s + every]) for s in range(0, cfg.train.steps, every)
                 if s >= calibration and s + every <= cfg.train.steps]
    return min(intervals), sum(intervals) / len(intervals)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default="configs/stage1_paper.yaml")
    parser.add_argument("--world-size", type=int, default=64)
    parser.add_argument("--text-tokens", type=int, default=None, help="default: model.max_text_tokens")
    parser.add_argument("--human-share", type=float, default=0.5, help="human clips' share of the corpus")
    parser.add_argument("overrides", nargs="*", help="config key=value")
    args = parser.parse_args(argv)
    cfg = load_config(args.config, args.overrides)
    text = args.text_tokens or cfg.model.max_text_tokens
    fewest, mean = interval_flops(cfg, text)
    budget, n, holdout = cfg.log.val_time_budget, cfg.data.val_clips, cfg.data.holdout
    robot_only = cfg.data.robot_fraction >= 1.0
    share = 0.0 if robot_only else args.human_share
    print(f"{args.config}: {args.world_size} ranks, log.val_every {cfg.log.val_every}, data.val_clips {n}, "
          f"data.holdout {holdout:g}, {text} text tokens, human share {share:g}")
    print(f"training per rank between validations: {fewest:.3e} FLOPs (fewest), {mean:.3e} (mean)")
    print(f"{'corpus clips':>13} {'val clips':>10} {'per rank':>9} {'val FLOPs/rank':>15} {'worst':>7} {'mean':>7}")

    def ratio(corpus: float) -> tuple[float, float, float]:
        clips = n + holdout * corpus
        per_rank = math.ceil(clips / args.world_size)
        flops = validation_flops(cfg.model, text, per_rank * share, per_rank * (1 - share))
        return per_rank, flops / fewest, flops / mean

    for corpus in SIZES:
        per_rank, worst, avg = ratio(corpus)
        print(f"{corpus:>13,} {n + holdout * corpus:>10,.0f} {per_rank:>9,} "
              f"{validation_flops(cfg.model, text, per_rank * share, per_rank * (1 - share)):>15.3e} "
              f"{worst:>6.1%} {avg:>6.1%}")
    lo, hi = 0.0, 1e12  # the largest corpus whose worst interval stays within the budget
    for _ in range(100):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if ratio(mid)[1] <= budget else (lo, mid)
    print(f"largest corpus within log.val_time_budget {budget:.0%} (worst interval): {lo:,.0f} clips"
          + ("" if holdout else " (no holdout: any size)"))


if __name__ == "__main__":
    main()
