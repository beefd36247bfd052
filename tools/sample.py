"""Run the policy's inference on one clip of a shard: the action chunk as JSON and a picture of the predicted World.

    python tools/sample.py --checkpoint runs/demo/stage2 --shard data/toy/val/robot/SHARD.tar --index 0 --out out/
        [--seed 0] [--encoders DIR] [--world-steps 35] [--action-steps 35] [--refine-steps 8] [--device cpu]

``--checkpoint`` is a run directory (its newest complete checkpoint), a checkpoint directory or
an exported ``.safetensors`` (awam_dist/infer/policy.py). The clip's stored latents are the
input (history RGB slots, text features, state); it writes

- ``OUT/actions.json``: the de-normalised T_A x d_A action chunk (a list of lists);
- ``OUT/sample.json``: the clip's key, instruction, seed, sampler settings, the target chunk
  (de-normalised) and the error of the prediction against it;
- ``OUT/preview.png``: the stored source frames, target and predicted RGB and heatmaps decoded
  by the data set's video VAE (the tiny random one for toy data), target and predicted afd
  fields with their peaks ringed, and the predicted and target action chunks plotted.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from awam_dist.data.sampler import ROBOT  # noqa: E402
from awam_dist.data.shards import collate, read_samples  # noqa: E402
from awam_dist.infer.policy import load_policy  # noqa: E402
from awam_dist.infer.sampler import SamplerConfig, generate  # noqa: E402
from awam_dist.train.validation import field_picture, peak_errors, picture_grid  # noqa: E402
from tools.inspect_shard import plot_actions  # noqa: E402


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--shard", required=True, type=Path, help="a robot shard (.tar)")
    p.add_argument("--index", type=int, default=0, help="the clip's position among the shard's good samples")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--encoders", help="the encoders/ directory the data was built with (default: found)")
    p.add_argument("--stats", help="normalisation statistics (default: the run's data.stats)")
    p.add_argument("--device", default="cpu")
    defaults = SamplerConfig()
    p.add_argument("--world-steps", type=int, default=defaults.world_steps)
    p.add_argument("--action-steps", type=int, default=defaults.action_steps)
    p.add_argument("--refine-steps", type=int, default=defaults.refine_steps)
    return p.parse_args(argv)


def main(argv=None) -> dict:
    args = parse(argv)
    sampler = SamplerConfig(world_steps=args.world_steps, action_steps=args.action_steps,
                            refine_steps=args.refine_steps)
    try:
        policy = load_policy(args.checkpoint, args.encoders, args.device, args.stats, sampler=sampler)
    except ValueError as exc:
        sys.exit(f"error: {exc}")
    cfg, m = policy.cfg, policy.cfg.model
    source = {"name": "sample", "kind": ROBOT, "shards": [str(args.shard)]}
    samples = read_samples([source], ROBOT, m, args.index + 1, args.stats or list(cfg.data.stats) or None,
                           affordance_optional=True, extra=("frames.npy",))
    if len(samples) <= args.index:
        sys.exit(f"error: {args.shard} has {len(samples)} good robot samples; --index {args.index} is out of range")
    sample = samples[args.index]
    batch = collate([sample], policy.device)
    generator = torch.Generator(policy.device).manual_seed(args.seed)
    out = generate(policy.model, batch["rgb"][:, :, : m.history_slots], batch["text"], batch.get("text_mask"),
                   batch["state"], sampler, generator)
    actions = policy.action_scale(out.action[0]).cpu().numpy()
    target = policy.action_scale(batch["action"][0]).cpu().numpy()

    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "actions.json").write_text(json.dumps(actions.round(6).tolist()))
    errors = {"action_mse_normalised": float(((out.action[0] - batch["action"][0].float()) ** 2).mean()),
              "action_mae": float(np.abs(actions - target).mean())}
    if out.fields is not None and "afd" in batch:
        errors["afd_peak_error_px"] = peak_errors(out.fields[0].cpu().numpy(), batch["afd"][0].cpu().numpy(),
                                                  m.frames_per_slot)
    report = {"key": sample["__key__"], "instruction": sample["meta"]["instruction"], "seed": args.seed,
              "checkpoint": str(args.checkpoint), "sampler": asdict(sampler), "target": target.round(6).tolist(),
              **errors}
    (args.out / "sample.json").write_text(json.dumps(report, indent=1))
    preview(args, policy, sample, batch, out, actions, target, report).save(args.out / "preview.png")
    peaks = [None if e is None else round(e, 1) for e in errors.get("afd_peak_error_px", [])]
    print(f"{sample['__key__']} '{report['instruction']}': action MAE {errors['action_mae']:.4f} vs the target"
          + (f", afd peak error per slot {peaks} px" if peaks else ""))
    print(f"wrote {args.out / 'actions.json'}, {args.out / 'sample.json'}, {args.out / 'preview.png'}")
    return report


def preview(args, policy, sample, batch, out, actions, target, report) -> Image.Image:
    m, encoders = policy.cfg.model, policy.encoders
    rows = []
    if "frames" in sample:
        rows.append(("source frames", list(sample["frames"][m.history_frames:])))
    heat_t = batch["heat"][0].float().cpu().numpy() if "heat" in batch else None
    heat_p = out.world["heat"][0].cpu().numpy() if "heat" in out.world else None
    frames_t, heat_frames_t = encoders.decode_clip(batch["rgb"][0].float().cpu().numpy(), heat_t)
    frames_p, heat_frames_p = encoders.decode_clip(out.rgb[0].cpu().numpy(), heat_p)
    rows += [("RGB target", list(frames_t[m.history_frames:])), ("RGB predicted", list(frames_p[m.history_frames:]))]
    if heat_frames_t is not None and heat_frames_p is not None:
        rows += [("heat target", list(heat_frames_t)), ("heat predicted", list(heat_frames_p))]
    if "afd" in batch:
        rows.append(("afd target", [field_picture(f) for f in batch["afd"][0].cpu().numpy()]))
    if out.fields is not None:
        rows.append(("afd predicted", [field_picture(f) for f in out.fields[0].cpu().numpy()]))
    grid = picture_grid(f"{report['key']}  '{report['instruction']}'  seed {args.seed}  "
                        f"action MAE {report['action_mae']:.4f}", rows)
    plots = [("target actions", plot_actions(target)), ("predicted actions", plot_actions(actions))]
    canvas = Image.new("RGB", (max(grid.width, 150 + sum(p.width + 20 for _, p in plots)),
                               grid.height + plots[0][1].height + 20), "white")
    canvas.paste(grid, (0, 0))
    draw, x = ImageDraw.Draw(canvas), 150
    for label, plot in plots:
        draw.text((x, grid.height + 2), label, fill="black")
        canvas.paste(plot, (x, grid.height + 16))
        x += plot.width + 20
    return canvas


if __name__ == "__main__":
    main()
