"""Held-out evaluation during training: validation flow losses and previews of a predicted World.

**Validation losses** (every ``log.val_every`` steps): the first ``log.val_samples`` good
clips of each kind in ``data.validation`` and the holdout of the training sources
(``data.holdout``; sorted shard order, the same on every rank) with
fixed per-sample noise and flow times, evaluated without gradient by the joint objective
(``lambda_action`` 1): ``val_loss_rgb``, ``val_loss_afd``, ``val_loss_heat``, ``val_loss_rec``
and, on robot clips, ``val_loss_action``. Fixed data and noise make the numbers comparable
across steps and runs; every rank computes the same ones (the SPMD rule holds).

**Preview** (every ``log.preview_every`` steps): the model's predicted World for the first
robot validation clip (``log.preview_world_steps`` Euler steps from fixed noise) beside the
target, written to ``previews/step_XXXXXXXX.png`` by rank 0: RGB frames (the stored source
frames when the shards keep them, then target and predicted latents decoded by the data
set's VAE), the afd fields (target, and predicted ones decoded by the codec) with their
peaks ringed, and the heatmaps (decoded). The **affordance localisation error**
``afd_peak_error_px`` is, per future latent slot (4 frames each), the mean distance in pixels
between the predicted and the target field's peak over the frames whose target has a field:
it grows where a prediction drifts in space or over the horizon.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw

from awam_dist.config import Config, ModelConfig
from awam_dist.data.encoders import VideoDecoder, find_vae
from awam_dist.data.sampler import HUMAN, ROBOT
from awam_dist.data.shards import collate, read_samples
from awam_dist.data.specs import SourceSpec
from awam_dist.data.stats import resolve_stats
from awam_dist.data.subset import holdout_split
from awam_dist.data.synthetic import sample_noise
from awam_dist.data.targets import jet, peak_distances

log = logging.getLogger(__name__)

VAL_STEP = -1  # the noise of validation sample i is sample_noise(seed, VAL_STEP, kind index, i)


def peak_errors(predicted: np.ndarray, target: np.ndarray, frames_per_slot: int) -> list[float | None]:
    """Per slot of ``frames_per_slot`` frames: the mean afd peak error (:func:`peak_distances`; None: no target)."""
    errors = []
    for start in range(0, len(target), frames_per_slot):
        distances = peak_distances(predicted[start:start + frames_per_slot], target[start:start + frames_per_slot])
        errors.append(float(np.mean(distances)) if distances else None)
    return errors


def field_picture(field: np.ndarray) -> np.ndarray:
    """A field in [0, 1] as a jet-coloured uint8 image with its peak ringed in white."""
    image = Image.fromarray((jet(field) * 255).round().astype(np.uint8))
    if field.max() > 0:
        row, col = np.unravel_index(np.argmax(field), field.shape)
        radius = max(2, field.shape[0] // 16)
        ImageDraw.Draw(image).ellipse((col - radius, row - radius, col + radius, row + radius), outline="white")
    return np.asarray(image)


def picture_grid(title: str, rows: list[tuple[str, list[np.ndarray]]], scale: int = 2) -> Image.Image:
    """Rows of equally sized uint8 images under a title, each row with its label on the left."""
    label_width, pad, top = 150, 4, 24
    h, w = rows[0][1][0].shape[:2]
    h, w = h * scale, w * scale
    width = label_width + max(len(images) for _, images in rows) * (w + pad)
    canvas = Image.new("RGB", (width, top + len(rows) * (h + pad)), "white")
    draw = ImageDraw.Draw(canvas)
    draw.text((pad, pad), title, fill="black")
    for r, (label, images) in enumerate(rows):
        y = top + r * (h + pad)
        draw.multiline_text((pad, y + 2), label, fill="black")
        for c, image in enumerate(images):
            canvas.paste(Image.fromarray(image).resize((w, h), Image.NEAREST), (label_width + c * (w + pad), y))
    return canvas


def world_rows(cfg: ModelConfig, decoder, frames: np.ndarray | None, target: dict | None,
               predicted: dict) -> list[tuple[str, list[np.ndarray]]]:
    """The picture rows of a predicted World beside its target (training previews, tools/sample.py).

    ``frames``: the clip's 17 source frames (or only the observed ones when there is no target),
    shown from the first future frame on; ``target`` and ``predicted``: {'rgb': [C, S, h, w] with
    the history slots, 'heat': [C, future slots, h, w] or None, 'fields': [T, H, W] or None};
    ``decoder`` (a :class:`VideoDecoder` or the :class:`FrozenEncoders`, None: no RGB or heat rows)
    decodes the latents.
    """
    rows = []
    if frames is not None:
        rows.append(("source frames", list(frames[cfg.history_frames:])) if target is not None
                    else ("observed frames", list(frames)))
    worlds = [("target", target), ("predicted", predicted)] if target is not None else [("predicted", predicted)]
    if decoder is not None:
        decoded = {name: decoder.decode_clip(world["rgb"], world["heat"]) for name, world in worlds}
        rows += [(f"RGB {name}\n(decoded)", list(decoded[name][0][cfg.history_frames:])) for name, _ in worlds]
        rows += [(f"heat {name}\n(decoded)", list(decoded[name][1])) for name, _ in worlds
                 if decoded[name][1] is not None]
    rows += [(f"afd {name}", [field_picture(f) for f in world["fields"]]) for name, world in worlds
             if world["fields"] is not None]
    return rows


def validation_sources(cfg: Config) -> list[SourceSpec]:
    """``data.validation`` and the stratified holdout of the training sources (``data.holdout``, data/subset.py)."""
    held = holdout_split(cfg.data.sources, cfg.data.holdout)[1] if cfg.data.source == "shards" else []
    return [SourceSpec.parse(s) for s in cfg.data.validation] + held


class Validator:
    """Fixed validation batches of :func:`validation_sources`; computes validation losses and writes previews."""

    def __init__(self, cfg: Config, model, device: torch.device, run_dir: Path, is_main: bool):
        self.cfg, self.device, self.is_main = cfg, device, is_main
        self.out = Path(run_dir) / "previews"
        stats = resolve_stats(list(cfg.data.stats) or None)
        sources = validation_sources(cfg)
        self.batches, self.noise, self.first = {}, {}, {}
        for index, kind in enumerate((HUMAN, ROBOT)):
            if not any(s.kind == kind for s in sources):
                continue
            samples = read_samples(sources, kind, cfg.model, cfg.log.val_samples, stats,
                                   cfg.data.affordance_optional, extra=("frames.npy",))
            if not samples:
                raise ValueError(f"data.validation has no readable {kind} sample")
            self.first[kind] = samples[0]
            self.batches[kind] = collate(samples, device)
            self.noise[kind] = sample_noise(model, cfg.run.seed, VAL_STEP, index, range(len(samples)), device)
        self.decoder = None
        vae = Path(cfg.log.encoders) if cfg.log.encoders else find_vae(
            Path(sources[0].expand()[0]).parent)
        if cfg.log.preview_every and is_main:
            if vae is None:
                log.warning("no saved VAE found for the previews (log.encoders); they show the afd fields only")
            else:
                self.decoder = VideoDecoder(vae / "vae" if (vae / "vae").is_dir() else vae, cfg.model)

    @torch.no_grad()
    def losses(self, module) -> dict[str, float]:
        out = {}
        for kind, batch in self.batches.items():
            terms = module(batch, noise=self.noise[kind], action_path="joint", lambda_action=1.0)
            for name, value in terms.items():
                if name.startswith("loss_") and (name != "loss_action" or kind == ROBOT):
                    out.setdefault(f"val_{name}", []).append(float(value))
        return {name: float(np.mean(values)) for name, values in out.items()}

    @torch.no_grad()
    def preview(self, module, step: int) -> dict:
        """The predicted World of the first robot (else human) validation clip; rank 0 writes the PNG."""
        cfg, m = self.cfg, self.cfg.model
        kind = ROBOT if ROBOT in self.batches else HUMAN
        batch = {k: v[:1] for k, v in self.batches[kind].items()}
        noise = {k: v[:1] for k, v in self.noise[kind].items()}
        world = module(batch, objective="predict", noise=noise, steps=cfg.log.preview_world_steps,
                       shift=cfg.sampler.world_shift)
        fields = world["fields"][0].cpu().numpy() if "fields" in world else None
        if not self.is_main:
            return {}
        row = {}
        target_fields = batch["afd"][0].cpu().numpy() if "afd" in batch else None
        if fields is not None and target_fields is not None:
            row["afd_peak_error_px"] = peak_errors(fields, target_fields, m.frames_per_slot)
        sample = self.first[kind]
        history = batch["rgb"][0, :, : m.history_slots].float().cpu().numpy()
        predicted = {"rgb": np.concatenate([history, world["rgb"][0].float().cpu().numpy()], axis=1),
                     "heat": world["heat"][0].float().cpu().numpy() if "heat" in world else None, "fields": fields}
        target = {"rgb": batch["rgb"][0].float().cpu().numpy(),
                  "heat": batch["heat"][0].float().cpu().numpy() if "heat" in batch else None, "fields": target_fields}
        rows = world_rows(m, self.decoder, sample.get("frames"), target, predicted)
        self.out.mkdir(parents=True, exist_ok=True)
        path = self.out / f"step_{step:08d}.png"
        errors = row.get("afd_peak_error_px")
        title = (f"step {step}  {sample['__key__']}  '{sample['meta']['instruction']}'  "
                 f"afd peak error per future slot (px): {errors}")
        picture_grid(title, rows).save(path)
        row["preview"] = str(path)
        return row
