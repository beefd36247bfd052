"""Training curves from ``metrics.jsonl``: one PNG of the loss terms over the steps, and a printed summary.

    python tools/plot_metrics.py runs/demo/stage1 runs/demo/stage2 --out runs/demo/curves.png

Each run directory becomes one column of panels: the World flow losses (train, thin; and
validation over the whole validation set, thick with markers: ``val/all/robot/loss_*`` solid,
``val/all/human/loss_*`` dashed), the Action loss (train ``loss_action`` where a robot micro-batch
ran, and ``val/all/robot/loss_action``),
the codec reconstruction loss (beside an all-zero output's during calibration: a codec
still at that line has not learned the peaks), and the curriculum (``lambda_action``, ``p_joint``, ``p_sync``,
``p_predicted_world``) with the phases shaded. The summary prints, per run and validation
term, the first and last values and their ratio (how far the loss fell), then where the
run's metrics, previews and checkpoints are.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

WORLD_TERMS = ("loss_rgb", "loss_afd", "loss_heat")
CURRICULUM = ("lambda_action", "p_joint", "p_sync", "p_predicted_world")
PHASE_COLOURS = {"calibration": "#f2d7d5", "world_warmup": "#d6eaf8", "action": "#ffffff", "adaptation": "#e8f8f5"}


def read_rows(run_dir: Path) -> list[dict]:
    path = run_dir / "metrics.jsonl"
    if not path.is_file():
        raise SystemExit(f"error: {path} does not exist (is {run_dir} a run directory?)")
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        try:
            rows.append(json.loads(line))
        except ValueError:
            print(f"warning: {path}:{number} is not JSON (a torn last line?); skipped", file=sys.stderr)
    return rows


def series(rows: list[dict], key: str) -> tuple[list[int], list[float]]:
    points = [(r["step"], r[key]) for r in rows if isinstance(r.get(key), (int, float)) and math.isfinite(r[key])]
    return [s for s, _ in points], [v for _, v in points]


def shade_phases(ax, rows: list[dict]) -> None:
    start = 0
    for i, row in enumerate(rows):
        last = i + 1 == len(rows) or rows[i + 1].get("phase") != row.get("phase")
        if last:
            ax.axvspan(start, row["step"], color=PHASE_COLOURS.get(row.get("phase"), "#ffffff"), zorder=0)
            start = row["step"]


def plot(runs: list[tuple[Path, list[dict]]], out: Path) -> None:
    panels = ("World flow losses", "Action loss", "codec reconstruction", "curriculum")
    fig, axes = plt.subplots(len(panels), len(runs), figsize=(6 * len(runs), 10), squeeze=False, sharex="col")
    for col, (run_dir, rows) in enumerate(runs):
        world, action, rec, curriculum = axes[:, col]
        for term, colour in zip(WORLD_TERMS, ("tab:blue", "tab:orange", "tab:red")):
            world.plot(*series(rows, term), color=colour, alpha=0.35, lw=0.8, label=f"train {term}")
            for kind, style in (("robot", "-"), ("human", "--")):
                world.plot(*series(rows, f"val/all/{kind}/{term}"), color=colour, lw=2, ls=style, marker="o", ms=3,
                           label=f"val {kind} {term}")
        action.plot(*series(rows, "loss_action"), color="tab:green", alpha=0.35, lw=0.8, label="train loss_action")
        action.plot(*series(rows, "val/all/robot/loss_action"), color="tab:green", lw=2, marker="o", ms=3,
                    label="val loss_action")
        rec.plot(*series(rows, "loss_rec"), color="tab:purple", alpha=0.35, lw=0.8, label="train loss_rec")
        rec.plot(*series(rows, "val/all/robot/loss_rec"), color="tab:purple", lw=2, marker="o", ms=3,
                 label="val robot loss_rec")
        rec.plot(*series(rows, "rec_zero"), color="tab:gray", ls="--", lw=0.8, label="all-zero output (calibration)")
        for term in CURRICULUM:
            curriculum.plot(*series(rows, term), lw=1.5, label=term)
        curriculum.set_ylim(-0.05, 1.05)
        curriculum.set_xlabel("optimiser step")
        for ax, name in zip(axes[:, col], panels):
            shade_phases(ax, rows)
            ax.set_title(f"{run_dir.name}: {name}", fontsize=9)
            if ax is not curriculum and ax.lines and any(len(line.get_xdata()) for line in ax.lines):
                ax.set_yscale("log")
            if ax.lines:
                ax.legend(fontsize=6, loc="upper right")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def summary(run_dir: Path, rows: list[dict]) -> list[str]:
    lines = [f"{run_dir}: {len(rows)} steps, phases {' -> '.join(dict.fromkeys(r.get('phase', '?') for r in rows))}"]
    for key in sorted({k for r in rows for k in r if k.startswith("val/") and "/loss_" in k}):
        steps, values = series(rows, key)
        if len(values) >= 2 and values[-1] > 0:
            lines.append(f"  {key:>36}: {values[0]:.4f} (step {steps[0]}) -> {values[-1]:.4f} (step {steps[-1]}), "
                         f"fell {values[0] / values[-1]:.2f}x")
    previews = sorted((run_dir / "previews").glob("*.png"))
    checkpoints = sorted((run_dir / "checkpoints").glob("step_*"))
    lines.append(f"  metrics:     {run_dir / 'metrics.jsonl'}")
    if previews:
        lines.append(f"  previews:    {run_dir / 'previews'} ({len(previews)} PNG, last {previews[-1].name})")
    if checkpoints:
        lines.append(f"  checkpoints: {run_dir / 'checkpoints'} (newest {checkpoints[-1].name})")
    if (run_dir / "wandb").is_dir():
        lines.append(f"  W&B (offline; `wandb sync` uploads): {run_dir / 'wandb'}")
    return lines


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run directories (each holds metrics.jsonl)")
    parser.add_argument("--out", type=Path, help="PNG to write (default: <first run>/curves.png)")
    args = parser.parse_args(argv)
    runs = [(run, read_rows(run)) for run in args.runs]
    out = args.out or args.runs[0] / "curves.png"
    plot(runs, out)
    for run, rows in runs:
        print("\n".join(summary(run, rows)))
    print(f"curves: {out}")


if __name__ == "__main__":
    main()
