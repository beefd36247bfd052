"""Does the Action Expert read the affordance stream? Attention mass and chunk dependence per World stream.

    python tools/probe_action_reads.py runs/bench-policy-42/full --out runs/probe-43/full

Runs a benchmark variant's Stage II checkpoint (``VARIANT_DIR/stage2``) through its sampler on the data set's
held-out (``val``) clips and on training clips spread over the training episodes (``--train-episodes``, a few clips
each; a probe of what the model does, not a score), and reports (awam_dist/eval/action_reads.py):

- per Action block, the share of the action queries' attention on RGB, afd and its own tokens, beside the
  share of the keys each stream holds;
- for each World stream the Action reads, and for all of them at once, the chunk sampled with that stream's keys
  and values taken from another clip (the World unchanged): how far the chunk moves (mean squared change, normalised
  action units) and its error against the recorded chunk, with the Wilcoxon signed-rank test per episode against
  the unperturbed chunk's; beside the other clip's own chunk, the change if the chunk followed the World alone.

Writes ``OUT/action_reads.json`` and ``OUT/action_reads.png``.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, replace
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from awam_dist.data.shards import read_samples  # noqa: E402
from awam_dist.eval.action_reads import action_spans, probe  # noqa: E402
from awam_dist.eval.baselines import actions  # noqa: E402
from awam_dist.eval.metrics import episode_errors, episode_of, grouped, wilcoxon_paired  # noqa: E402
from awam_dist.infer.policy import load_policy  # noqa: E402


def clips(data: Path, cfg, train_episodes: int, per_episode: int, seed: int) -> list[dict]:
    """The val clips, and ``per_episode`` clips of each of ``train_episodes`` training episodes, shuffled."""
    stats = [str(data / "stats.json")]
    val = read_samples([{"name": "v", "kind": "robot", "shards": [str(data / "val" / "robot" / "*.tar")]}], "robot",
                       cfg.model, 10 ** 9, stats)
    train = read_samples([{"name": "r", "kind": "robot", "shards": [str(data / "robot" / "*.tar")]}], "robot",
                         cfg.model, 10 ** 9, stats)
    rng = np.random.default_rng(seed)
    by_episode = grouped(train, train)
    chosen = sorted(by_episode)[:: max(1, len(by_episode) // max(1, train_episodes))][:train_episodes]
    picked = [c for e in chosen for c in
              [by_episode[e][i] for i in sorted(rng.choice(len(by_episode[e]), min(per_episode, len(by_episode[e])),
                                                           replace=False))]]
    samples = [*val, *picked]
    return [samples[i] for i in rng.permutation(len(samples))]


def summary(result: dict, samples: list[dict]) -> dict:
    """Per condition, the chunk's error and its change against the unperturbed chunk, per episode and overall."""
    target, base = actions(samples), result["chunks"]["as is"]
    base_errors = episode_errors(base, target, samples)
    out = {}
    for condition, chunks in result["chunks"].items():
        errors = episode_errors(chunks, target, samples)
        row = {"mse": float(np.mean(list(errors.values()))),
               "change": float(np.mean(list(episode_errors(chunks, base, samples).values())))}
        if condition != "as is":
            keys = sorted(errors)
            row["against_as_is"] = wilcoxon_paired([errors[k] for k in keys], [base_errors[k] for k in keys])
        out[condition] = row
    return out


def picture(result: dict, rows: dict, path: Path, title: str) -> None:
    mass, uniform = result["mass"], result["uniform"]
    streams = list(uniform)
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    layers = sorted(mass)
    width = 0.8 / (len(layers) + 1)
    x = np.arange(len(streams))
    for i, layer in enumerate(layers):
        left.bar(x + i * width, [mass[layer].get(s, 0) for s in streams], width, label=f"Action block {layer}")
    left.bar(x + len(layers) * width, [uniform[s] for s in streams], width, color="0.7", label="share of the keys")
    left.set_xticks(x + width * len(layers) / 2, streams)
    left.set_ylabel("attention mass of the action queries")
    left.legend(fontsize=8)
    conditions = [c for c in rows if c != "as is"]
    right.bar(np.arange(len(conditions)), [rows[c]["change"] for c in conditions], color="tab:orange")
    right.set_xticks(np.arange(len(conditions)), [f"{c} from\nanother clip" if c != "neighbour" else
                                                  "the other clip's\nown chunk" for c in conditions])
    right.set_yscale("log")
    right.set_ylabel("chunk's mean squared change (log)")
    right.set_title(f"chunk error as is: {rows['as is']['mse']:.3f}", fontsize=9)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("variant_dir", type=Path, help="a benchmark variant's directory (OUT/VARIANT), with stage2/")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--data", type=Path, help="the data set (default: the variant directory's ../data)")
    p.add_argument("--train-episodes", type=int, default=30)
    p.add_argument("--per-episode", type=int, default=2, help="training clips per training episode")
    p.add_argument("--action-noise", type=float, default=0.0, help="the sampler's (the bench preset's: 0)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    policy = load_policy(args.variant_dir / "stage2")
    sampler = replace(policy.sampler, action_noise=args.action_noise)
    samples = clips(args.data or args.variant_dir.parent / "data", policy.cfg, args.train_episodes,
                    args.per_episode, args.seed)
    print(f"{len(samples)} clips of {len(grouped(samples, samples, episode_of))} episodes; sampling each with the "
          f"streams as they are and with {', '.join(action_spans(policy.model))} and all of them from another clip")
    result = probe(policy.model, sampler, samples, seed=args.seed, progress=True)
    rows = summary(result, samples)
    print(f"{'Action block':<14}" + "".join(f"{s:>10}" for s in result["uniform"]))
    for layer, shares in sorted(result["mass"].items()):
        print(f"{layer:<14}" + "".join(f"{shares.get(s, 0):>10.3f}" for s in result["uniform"]))
    print(f"{'keys (uniform)':<14}" + "".join(f"{v:>10.3f}" for v in result["uniform"].values()))
    for condition, row in rows.items():
        test = row.get("against_as_is")
        tail = "" if test is None else (f"  error vs as is: p = {test['p']:.3g} (lower as is on {test['b_lower']} "
                                        f"of {test['n']} episodes)")
        print(f"{condition:<8} chunk MSE {row['mse']:.4f}  change {row['change']:.4f}{tail}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "action_reads.json").write_text(json.dumps(
        {"variant_dir": str(args.variant_dir), "clips": len(samples), "sampler": asdict(sampler),
         "spans": result["spans"], "mass": result["mass"], "uniform": result["uniform"], "conditions": rows},
        indent=1, default=str))
    picture(result, rows, args.out / "action_reads.png", f"{args.variant_dir}: what the Action Expert reads")
    print(f"wrote {args.out / 'action_reads.json'} and action_reads.png")


if __name__ == "__main__":
    main()
