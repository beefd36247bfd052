"""How well a trained policy reproduces its own training clips, and where the error comes from (the overfit check's
diagnosis, docs/benchmarks.md "The overfit check").

    python tools/fit_check.py runs/bench-overfit/full/stage2 --out runs/bench-overfit/fit_check \
        [--shards 'DIR/*.tar' ...] [--stats stats.json] [--clips 256] [--probe-steps 2000] [sampler options]

``CHECKPOINT`` is a run directory (its newest complete checkpoint), a checkpoint directory or an export. The clips
are the robot clips of ``--shards`` (default: the run's own training sources, ``data.sources``), normalised with
``--stats`` (default: the run's ``data.stats``), ``--clips`` of them spread evenly over the sorted shard order. For
each it measures the chunk error under the conditions of awam_dist/eval/fit_check.py (the sampler, the chunk on
the predicted and on the clean World, with and without the sampler's noise) and the denoising error by noise level;
``--probe-steps N`` trains a copy of the Action Expert N more updates on the same clips and measures again. Writes
OUT/fit_check.json and OUT/fit_check.png and prints a table.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

from awam_dist.data.sampler import ROBOT
from awam_dist.data.shards import read_samples
from awam_dist.eval.fit_check import CONDITIONS, fit_check, plot_fit_check
from awam_dist.files import write_text_atomically
from awam_dist.infer.policy import model_from_params, read_checkpoint
from awam_dist.infer.sampler import add_sampler_arguments, sampler_overrides


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint", type=Path, help="run directory, checkpoint directory or .safetensors export")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--shards", nargs="+", help="robot shard globs (default: the run's data.sources)")
    p.add_argument("--stats", type=Path, help="stats.json (default: the run's data.stats)")
    p.add_argument("--clips", type=int, default=256, help="clips scored, spread evenly over the shards' clips")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--probe-steps", type=int, default=0, help="more Action Expert updates on the same clips")
    p.add_argument("--probe-lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    add_sampler_arguments(p)
    return p.parse_args(argv)


def main(argv=None) -> dict:
    args = parse(argv)
    cfg, params = read_checkpoint(args.checkpoint)
    model = model_from_params(cfg, params)
    if model.action is None:
        raise SystemExit(f"{args.checkpoint}: this model has no Action Expert")
    sources = ([{"name": "clips", "kind": ROBOT, "shards": list(args.shards)}] if args.shards
               else list(cfg.data.sources))
    stats = [str(args.stats)] if args.stats else list(cfg.data.stats)
    samples = read_samples(sources, ROBOT, cfg.model, 10 ** 9, stats or None)
    samples = samples[::max(1, len(samples) // max(1, args.clips))][: args.clips]  # spread over every episode
    if not samples:
        raise SystemExit("no robot clips found in the shards given")
    sampler = replace(cfg.sampler, **sampler_overrides(args))
    report = fit_check(model, sampler, samples, args.probe_steps, args.probe_lr, args.batch, args.seed)
    report["checkpoint"] = str(args.checkpoint)
    args.out.mkdir(parents=True, exist_ok=True)
    write_text_atomically(args.out / "fit_check.json", json.dumps(report, indent=1))
    plot_fit_check(report, args.out / "fit_check.png")
    rows = [("trained", report["trained"])] + ([("probed", report["probe"])] if "probe" in report else [])
    print(f"{report['clips']} clips; a zero chunk scores {report['action_variance']:.4f}")
    print(f"{'':8s}" + "".join(f"{c:>22s}" for c in CONDITIONS))
    for label, row in rows:
        print(f"{label:8s}" + "".join(f"{row[c]:22.4f}" for c in CONDITIONS))
    for label, row in rows:
        print(f"denoising error ({label}) by tau: " + " ".join(f"{k}:{v:.3f}" for k, v in row["denoising"].items()))
    if "probe" in report:
        p = report["probe"]
        print(f"probe: {p['steps']} updates at lr {p['lr']}, loss {p['loss_first_50']:.4f} -> {p['loss_last_50']:.4f}")
    print(f"wrote {args.out / 'fit_check.json'} and {args.out / 'fit_check.png'}")
    return report


if __name__ == "__main__":
    main()
