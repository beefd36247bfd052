"""Run the policy's inference on one clip of a shard: the action chunk as JSON and a picture of the predicted World.

    python tools/sample.py --checkpoint runs/demo/stage2 --shard data/toy/val/robot/SHARD.tar --index 0 --out out/
        [--seed 0] [--encoders DIR] [--world-steps 35] [--action-steps 35] [--refine-steps 8] [--device cpu]
    python tools/sample.py --checkpoint runs/demo/stage2 --frames obs.npy --instruction "open the drawer" \
        [--state 0.1,0.6,0.2,0,0,0,1] --out out/

``--checkpoint`` is a run directory (its newest complete checkpoint), a checkpoint directory or
an exported ``.safetensors`` (awam_dist/infer/policy.py). With ``--shard`` the clip's stored
latents are the input (history RGB slots, text features, state) and its future is the
target; with ``--frames`` the observed frames are encoded by the data set's encoders, as the
policy server does, and there is no target. It writes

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
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw


from awam_dist.data.sampler import ROBOT  # noqa: E402
from awam_dist.data.shards import collate, read_samples  # noqa: E402
from awam_dist.infer.policy import Policy, load_policy  # noqa: E402
from awam_dist.infer.sampler import Generation, add_sampler_arguments, generate, sampler_overrides  # noqa: E402
from awam_dist.train.validation import peak_errors, picture_grid, world_rows  # noqa: E402
from tools.inspect_shard import plot_actions  # noqa: E402


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--shard", type=Path, help="a robot shard (.tar): the clip's stored latents are the input")
    p.add_argument("--index", type=int, default=0, help="the clip's position among the shard's good samples")
    p.add_argument("--frames", type=Path, help="instead of --shard: a .npy of uint8 [P, H, W, 3] observed frames")
    p.add_argument("--instruction", help="with --frames: the instruction")
    p.add_argument("--state", help="with --frames: the proprio state, comma-separated (default: zeros)")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--encoders", help="the encoders/ directory the data was built with (default: found)")
    p.add_argument("--stats", help="normalisation statistics (default: the run's data.stats)")
    p.add_argument("--device", default="cpu")
    add_sampler_arguments(p)
    args = p.parse_args(argv)
    if (args.shard is None) == (args.frames is None) or (args.frames is not None and not args.instruction):
        p.error("give --shard FILE, or --frames FILE.npy with --instruction TEXT")
    return args


def from_shard(args, policy: Policy) -> tuple[dict, dict, Generation]:
    """(the clip, its batch of stored latents, the generation) for --shard."""
    cfg, m = policy.cfg, policy.cfg.model
    source = {"name": "sample", "kind": ROBOT, "shards": [str(args.shard)]}
    samples = read_samples([source], ROBOT, m, args.index + 1, args.stats or list(cfg.data.stats) or None,
                           affordance_optional=True, extra=("frames.npy",))
    if len(samples) <= args.index:
        sys.exit(f"error: {args.shard} has {len(samples)} good robot samples; --index {args.index} is out of range")
    batch = collate([samples[args.index]], policy.device)
    generator = torch.Generator(policy.device).manual_seed(args.seed)
    out = generate(policy.model, batch["rgb"][:, :, : m.history_slots], batch["text"], batch.get("text_mask"),
                   batch["state"], policy.sampler, generator)
    return samples[args.index], batch, out


def from_frames(args, policy: Policy) -> tuple[dict, dict, Generation]:
    """(a clip-like record, no target batch, the generation) for --frames/--instruction/--state."""
    frames = np.load(args.frames, allow_pickle=False)
    dim = policy.cfg.model.action.state_dim
    state = np.zeros(dim, np.float32) if not args.state else np.array(args.state.split(","), dtype=np.float32)
    try:
        out = policy.generate(frames, args.instruction, state, args.seed)
    except ValueError as exc:
        sys.exit(f"error: {exc}")
    record = {"__key__": args.frames.name, "meta": {"instruction": args.instruction}, "frames": frames}
    return record, {}, out


def main(argv=None) -> dict:
    args = parse(argv)
    try:
        policy = load_policy(args.checkpoint, args.encoders, args.device, args.stats)
        policy.sampler = replace(policy.sampler, **sampler_overrides(args))  # the run's, where not given
        policy.sampler.check()
    except ValueError as exc:
        sys.exit(f"error: {exc}")
    sample, batch, out = from_shard(args, policy) if args.shard else from_frames(args, policy)
    actions = policy.action_scale(out.action[0]).cpu().numpy()
    report = {"key": sample["__key__"], "instruction": sample["meta"]["instruction"], "seed": args.seed,
              "checkpoint": str(args.checkpoint), "sampler": asdict(policy.sampler)}
    target = None
    if "action" in batch:
        target = policy.action_scale(batch["action"][0]).cpu().numpy()
        report.update(target=target.round(6).tolist(), action_mae=float(np.abs(actions - target).mean()),
                      action_mse_normalised=float(((out.action[0] - batch["action"][0].float()) ** 2).mean()))
    if out.fields is not None and "afd" in batch:
        report["afd_peak_error_px"] = peak_errors(out.fields[0].cpu().numpy(), batch["afd"][0].cpu().numpy(),
                                                  policy.cfg.model.frames_per_slot)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "actions.json").write_text(json.dumps(actions.round(6).tolist()))
    (args.out / "sample.json").write_text(json.dumps(report, indent=1))
    preview(policy, sample, batch, out, actions, target, report).save(args.out / "preview.png")
    peaks = [None if e is None else round(e, 1) for e in report.get("afd_peak_error_px", [])]
    print(f"{report['key']} '{report['instruction']}'"
          + (f": action MAE {report['action_mae']:.4f} vs the target" if target is not None else "")
          + (f", afd peak error per slot {peaks} px" if peaks else ""))
    print(f"wrote {args.out / 'actions.json'}, {args.out / 'sample.json'}, {args.out / 'preview.png'}")
    return report


def preview(policy: Policy, sample: dict, batch: dict, out: Generation, actions: np.ndarray,
            target_actions: np.ndarray | None, report: dict) -> Image.Image:
    """Predicted vs target (where the clip has one) RGB, heatmaps and afd fields, then the action chunks."""
    target = None if "rgb" not in batch else {
        "rgb": batch["rgb"][0].float().cpu().numpy(),
        "heat": batch["heat"][0].float().cpu().numpy() if "heat" in batch else None,
        "fields": batch["afd"][0].cpu().numpy() if "afd" in batch else None}
    predicted = {"rgb": out.rgb[0].cpu().numpy(),
                 "heat": out.world["heat"][0].cpu().numpy() if "heat" in out.world else None,
                 "fields": out.fields[0].cpu().numpy() if out.fields is not None else None}
    decoder = policy.encoders if policy.encoders.can_decode else None  # a frame encoder: the afd rows only
    rows = world_rows(policy.cfg.model, decoder, sample.get("frames"), target, predicted)
    title = f"{report['key']}  '{report['instruction']}'  seed {report['seed']}"
    if target_actions is not None:
        title += f"  action MAE {report['action_mae']:.4f}"
    grid = picture_grid(title, rows)
    plots = ([("target actions", plot_actions(target_actions))] if target_actions is not None else []) + [
        ("predicted actions", plot_actions(actions))]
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
