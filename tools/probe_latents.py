"""How well do a data set's frozen latents locate the task's target? A linear probe, per task.

    python tools/probe_latents.py runs/bench-policy-42/data runs/lever-45-effnet/data --out runs/probe-latents

For each data set (built by tools/build_metaworld.py): a ridge regression per task from a clip's current-frame RGB
latent slot to the afd peak of its first future frame, fitted on the training clips (robot and human), scored on
the held-out val clips in pixels, beside the training clips' mean peak (awam_dist/eval/latent_probe.py). With two
or more data sets of the same episodes (other encoders), the first is the reference: a Wilcoxon signed-rank test
of each other's errors against it over the held-out episodes (one item per episode and camera). Writes
``OUT/latent_probe.json`` and ``OUT/latent_probe.png``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from awam_dist.config import load_config  # noqa: E402
from awam_dist.data.shards import read_samples  # noqa: E402
from awam_dist.eval.latent_probe import compare, probe  # noqa: E402
from awam_dist.files import write_text_atomically  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def samples(data: Path, split: str | None, cfg) -> list[dict]:
    base = data / split if split else data
    if not (base / "robot").is_dir():
        raise SystemExit(f"{base} has no robot/ shards (a data set of tools/build_metaworld.py with --val-episodes)")
    return [s for kind in ("robot", "human")
            for s in read_samples([{"name": kind, "kind": kind, "shards": [str(base / kind / "*.tar")]}], kind,
                                  cfg.model, 10 ** 9)]


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("data", type=Path, nargs="+", help="data set directories (the first is the reference)")
    p.add_argument("--config", type=Path, default=REPO / "configs" / "stage1_small.yaml",
                   help="the run config whose model the data was built for")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    cfg = load_config(args.config)
    slot = cfg.model.history_slots - 1
    results = {}
    for data in args.data:
        results[str(data)] = probe(samples(data, None, cfg), samples(data, "val", cfg), slot)
        rows = results[str(data)]["tasks"]
        print(f"{data}: " + ", ".join(f"{t} {r['probe_px']:.2f} px (mean peak {r['mean_peak_px']:.2f})"
                                      for t, r in rows.items()))
    reference = results[str(args.data[0])]
    report = {"slot": slot, "data": {k: {"tasks": v["tasks"], "against_mean_peak": v["against_mean_peak"]}
                                      for k, v in results.items()},
              "against_reference": {str(d): compare(results[str(d)], reference) for d in args.data[1:]}}
    for d, r in results.items():
        m = r["against_mean_peak"]
        print(f"{d} against the mean peak: p = {m['p']:.2g} (lower on {m['a_lower']} of {m['n']} episodes)")
    for d, r in report["against_reference"].items():
        print(f"{d} against {args.data[0]}: p = {r['p']:.2g} (lower on {r['a_lower']}, higher on {r['b_lower']} of "
              f"{r['n']} episodes)")
    args.out.mkdir(parents=True, exist_ok=True)
    write_text_atomically(args.out / "latent_probe.json", json.dumps(report, indent=1) + "\n")
    tasks = list(reference["tasks"])
    fig, ax = plt.subplots(figsize=(1.8 * len(tasks) + 2, 3.2))
    width = 0.8 / (len(results) + 1)
    for i, (name, result) in enumerate(results.items()):
        ax.bar(np.arange(len(tasks)) + i * width, [result["tasks"].get(t, {}).get("probe_px", np.nan) for t in tasks],
               width, label=f"probe on {Path(name).parent.name}/{Path(name).name}")
    ax.bar(np.arange(len(tasks)) + len(results) * width, [reference["tasks"][t]["mean_peak_px"] for t in tasks],
           width, color="0.7", label="mean training peak")
    ax.set_xticks(np.arange(len(tasks)) + 0.4 - width / 2, tasks)
    ax.set_ylabel("val peak error (px)")
    ax.set_title("linear probe: current-frame latent -> afd peak")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(args.out / "latent_probe.png", dpi=120)
    print(f"wrote {args.out / 'latent_probe.json'} and latent_probe.png")
    return report


if __name__ == "__main__":
    main()
