"""Held-out evaluation during training: validation losses on the paper's validation set, and previews.

**Validation losses** (every ``log.val_every`` steps, and at every checkpoint when
``checkpoint.best_metric`` is one of them; ``log.val_every`` 0 turns validation, and with it
``checkpoints/best``, off): both parts of :mod:`awam_dist.data.validation_set`, the
fixed set of ``data.val_clips`` clips of ``data.validation`` (stratified by source) and every clip of
the training sources' holdout (``data.holdout``), scored with fixed per-clip noise and flow times
(seeded by the clip's place in its part, so the same on any rank count) by the joint objective
(``lambda_action`` 1), without gradient. The clips are split over the ranks, in batches of
``log.val_batch_size`` (weight-0 padding rows keep every rank's batches equal, the SPMD rule); sums
are all-reduced once. Reported per part, per source and per kind, as means over clips:

    val/<part>/<source>/<term>   part fixed | holdout; term loss_rgb, loss_afd, loss_heat, loss_rec,
    val/<part>/<kind>/<term>     loss_action (robot clips only); the afd, heat and rec terms over
    val/all/<kind>/<term>        the clips with an annotated field (data/batches.py afd_weight)

``val/<part>/<source or kind>/clips`` counts the clips each mean is over.
``val/all/robot/loss_action`` (both parts, every robot clip) is the paper's selection metric and
the default ``checkpoint.best_metric``. A clip that fails the schema check is logged, scored with
weight 0 and counted in ``val/bad_samples``. ``val/seconds`` is the validation's wall time.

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

import io
import logging
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from PIL import Image, ImageDraw

from awam_dist.config import VAL_TERMS, Config, ModelConfig
from awam_dist.data.batches import DeviceCopy, collate, collate_host
from awam_dist.data.encoders import VideoDecoder, find_vae
from awam_dist.data.frame_encoder import is_frame_encoder
from awam_dist.data.sampler import ROBOT
from awam_dist.data.schema import BadSample, validate
from awam_dist.data.specs import SourceSpec
from awam_dist.data.stats import Normalizer, resolve_stats
from awam_dist.data.subset import holdout_split
from awam_dist.data.synthetic import sample_noise
from awam_dist.data.targets import jet, peak_distances
from awam_dist.data.validation_set import PARTS, Group, ValClip, rank_batches, read_members, validation_groups

log = logging.getLogger(__name__)

VAL_STEP = -1  # the noise of validation clip i of part p is sample_noise(seed, VAL_STEP, PARTS.index(p), i)
AFFORDANCE_TERMS = ("loss_afd", "loss_heat", "loss_rec")  # weighed by afd_weight as well (model/awam.py weights)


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


def held_out_sources(cfg: Config) -> list[SourceSpec]:
    """The stratified holdout of the training sources (``data.holdout``, data/subset.py), as sources."""
    return holdout_split(cfg.data.sources, cfg.data.holdout)[1] if cfg.data.source == "shards" else []


def validation_sources(cfg: Config) -> list[SourceSpec]:
    """``data.validation`` and the holdout: every source validation reads."""
    return [SourceSpec.parse(s) for s in cfg.data.validation] + held_out_sources(cfg)


def metric_rows(groups: list[Group], sums: list[float]) -> dict[str, float]:
    """The reported means (module docstring) from each group's (sum, count) per VAL_TERMS, in group order."""
    pooled: dict[str, list[float]] = {}
    for g, group in enumerate(groups):
        for t, term in enumerate(VAL_TERMS):
            total, count = sums[2 * (g * len(VAL_TERMS) + t)], sums[2 * (g * len(VAL_TERMS) + t) + 1]
            for key in (f"val/{group.part}/{group.source}/{term}", f"val/{group.part}/{group.kind}/{term}",
                        f"val/all/{group.kind}/{term}"):
                entry = pooled.setdefault(key, [0.0, 0.0])
                entry[0] += total
                entry[1] += count
    out = {key: total / count for key, (total, count) in pooled.items() if count > 0}
    for key, (_, count) in pooled.items():  # the clips each mean is over (loss_rgb: every clip scored)
        if key.endswith("/loss_rgb"):
            out[key.removesuffix("loss_rgb") + "clips"] = int(round(count))
    return out


class Validator:
    """Scores the validation set (module docstring) on this rank's share; writes previews on rank 0."""

    def __init__(self, cfg: Config, model, device: torch.device, run_dir: Path, rank: int = 0, world_size: int = 1):
        self.cfg, self.device, self.rank, self.world_size = cfg, device, rank, world_size
        self.is_main = rank == 0
        self.model = model
        self.out = Path(run_dir) / "previews"
        self.stats = resolve_stats(list(cfg.data.stats) or None)
        self.normalize = Normalizer(self.stats, cfg.model) if self.stats else None
        self.groups = validation_groups(cfg.data.validation, held_out_sources(cfg), cfg.data.val_clips)
        if not self.groups:
            raise ValueError("data.validation and data.holdout hold no readable clip")
        batch_size = cfg.log.val_batch_size or cfg.train.micro_batch_size
        self.batches = [rank_batches(g, rank, world_size, batch_size) for g in self.groups]
        self.bad_samples = 0
        # a stand-in for padding and bad rows: the first good clip of each group (the same on every rank)
        self.stand_ins = [self._first_good(g) for g in self.groups]
        first = next((i for i, g in enumerate(self.groups) if g.kind == ROBOT), 0)
        self.preview_clip, self.first = self.stand_ins[first][0], self.stand_ins[first][1]
        self.clips = {part: sum(len(g.clips) for g in self.groups if g.part == part) for part in PARTS}
        if self.is_main:
            log.info("validation set: %s", ", ".join(f"{part} {n} clips" for part, n in self.clips.items()))
        self.decoder = None
        vae = Path(cfg.log.encoders) if cfg.log.encoders else find_vae(Path(self.preview_clip.path).parent)
        if vae is not None and (vae / "vae").is_dir():
            vae = vae / "vae"
        if cfg.log.preview_every and self.is_main:
            if vae is None or is_frame_encoder(vae):  # a frame encoder (log.encoders may name one) cannot decode
                log.warning("no VAE that decodes found for the previews (log.encoders; a frame encoder has no "
                            "decoder); they show the afd fields only")
            else:
                self.decoder = VideoDecoder(vae, cfg.model)

    def _decode(self, clip: ValClip, members: dict | None, error: str | None, extra: tuple[str, ...] = ()):
        """A clip's sample as training reads it (normalised robot state and action), or None (logged) if bad."""
        try:
            if error is not None:
                raise BadSample(error, clip.path, clip.key)
            sample = validate(members, self.cfg.model, clip.kind, clip.path, clip.key,
                              self.cfg.data.affordance_optional)
        except BadSample as exc:
            log.warning("validation: bad sample scored with weight 0: %s", exc)
            return None
        if self.normalize is not None and clip.kind == ROBOT:
            sample = self.normalize(sample)
        for name in extra:
            if name in members:
                sample[name.split(".")[0]] = np.load(io.BytesIO(members[name]), allow_pickle=False)
        sample["__key__"] = clip.key
        return sample

    def _first_good(self, group: Group) -> tuple[ValClip, dict]:
        for clip in group.clips:
            clip, members, error = next(read_members([clip]))
            sample = self._decode(clip, members, error, extra=("frames.npy",))
            if sample is not None:
                return clip, sample
        raise ValueError(f"validation: no readable clip of {group.source} in the {group.part} part")

    @torch.no_grad()
    def losses(self, module) -> dict[str, float]:
        """Every metric of the module docstring, the same on every rank."""
        start = time.perf_counter()
        reduced = self.sums(module)
        if dist.is_available() and dist.is_initialized():
            dist.all_reduce(reduced)
        values = reduced.tolist()  # the one host read of a validation
        self.bad_samples = int(values[-1])
        out = metric_rows(self.groups, values[:-1])
        out["val/bad_samples"] = self.bad_samples
        out["val/seconds"] = time.perf_counter() - start
        return out

    def sums(self, module) -> torch.Tensor:
        """This rank's (sum, count) per group and VAL_TERMS, then its bad clips, as one float64 device tensor."""
        zero = torch.zeros((), dtype=torch.float64, device=self.device)
        sums, bad = [], 0
        for g, (group, batches) in enumerate(zip(self.groups, self.batches)):
            totals = [zero] * (2 * len(VAL_TERMS))
            stand_in_clip, stand_in = self.stand_ins[g]
            for rows in batches:
                decoded = {clip: self._decode(clip, members, error)
                           for clip, members, error in read_members([c for c in rows if c is not None])}
                samples, weights, indices = [], [], []
                for clip in rows:
                    sample = decoded.get(clip) if clip is not None else None
                    bad += clip is not None and sample is None
                    samples.append(stand_in if sample is None else sample)
                    weights.append(0.0 if sample is None else 1.0)
                    indices.append((stand_in_clip if sample is None else clip).index)
                host = collate_host([{k: v for k, v in s.items() if k != "frames"} for s in samples])
                weight = torch.tensor(weights)
                afd_weight = weight * host["afd_weight"] if "afd_weight" in host else weight
                batch = DeviceCopy(host, self.device).take()
                batch["sample_weight"] = weight.to(self.device)
                noise = sample_noise(self.model, self.cfg.run.seed, VAL_STEP, PARTS.index(group.part), indices,
                                     self.device)
                terms = module(batch, noise=noise, action_path="joint", lambda_action=1.0)
                rows_n = len(rows)
                for t, term in enumerate(VAL_TERMS):
                    if term not in terms or (term == "loss_action" and group.kind != ROBOT):
                        continue
                    count = afd_weight if term in AFFORDANCE_TERMS else weight
                    totals[2 * t] = totals[2 * t] + terms[term].double() * rows_n
                    totals[2 * t + 1] = totals[2 * t + 1] + float(count.sum())
            sums += totals
        return torch.stack(sums + [zero + bad])

    @torch.no_grad()
    def preview(self, module, step: int) -> dict:
        """The predicted World of the first robot (else human) validation clip; rank 0 writes the PNG."""
        cfg, m = self.cfg, self.cfg.model
        sample = self.first
        batch = collate([{k: v for k, v in sample.items() if k != "frames"}], self.device)
        noise = sample_noise(self.model, cfg.run.seed, VAL_STEP, PARTS.index(self.preview_clip.part),
                             [self.preview_clip.index], self.device)
        world = module(batch, objective="predict", noise=noise, steps=cfg.log.preview_world_steps,
                       shift=cfg.sampler.world_shift)
        fields = world["fields"][0].cpu().numpy() if "fields" in world else None
        if not self.is_main:
            return {}
        row = {}
        target_fields = batch["afd"][0].cpu().numpy() if "afd" in batch else None
        if fields is not None and target_fields is not None:
            row["afd_peak_error_px"] = peak_errors(fields, target_fields, m.frames_per_slot)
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
