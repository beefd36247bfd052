"""Inspect one webdataset shard: print what each sample holds and draw one PNG per sample.

    python tools/inspect_shard.py OUT/robot/reach-000000.tar [--out DIR] [--limit N]
                                  [--config CONFIG] [--encoders DIR]

**Printed** per sample: its key and kind, the ``meta.json`` fields (instruction, dataset,
source, embodiment, fps, frames, then any extra field such as task, camera, episode,
current_frame, afd_valid), and each member's dtype, shape and value range as stored; for
robot samples with statistics (``OUT/stats.json``) also the normalised action/state ranges
that training will see. A last line sums up: samples read, good samples per kind, bad
samples; each bad sample follows with its key and the reason. A bad sample (one that
:func:`awam_dist.data.schema.validate` rejects, or that a truncated shard cut off) is
reported and skipped, never fatal.

**Drawn** into ``--out`` (default ``./inspect/<shard stem>/``), one ``<ordinal>_<key>.png``
per good sample, with the instruction as title and one row each for

- ``RGB source frames`` and ``heat target`` (only when the sample stores ``frames.npy``, as
  builders do with the tiny random encoders): the clip's frames as rendered, and the heatmap
  targets R(I, F) drawn from them and ``afd.npy``.
- ``RGB``: the clip's frames decoded from ``rgb.npy`` by the frozen VAE decoder when one is
  found, else a false-colour picture of the latents (channels 0-2 of each slot, each channel
  min-max normalised over the clip); the row label says which. History frames have grey
  captions, future frames black ones; captions are the frame indices of ``meta.frames``.
- ``afd``: the affordance fields, jet-coloured (0 dark blue, 1 dark red), the peak ringed.
- ``heat``: the heatmap frames, decoded (same rule as RGB). The VAE is causal, so the 3 future
  slots of ``heat.npy`` decode only behind history: the decoded latents are rgb's history slots
  followed by heat's future slots, and the future frames are kept.
- robot samples: the raw action chunk (one line per dimension, axes, legend) and the state.

**Found beside the shard** (``OUT/robot/x.tar`` -> data set directory ``OUT``): the model config
(needed for shapes) is ``--config``, else the ``config`` entry of ``OUT/build.json``, else
``configs/stage1_toy.yaml``; the VAE is ``--encoders`` (a directory holding ``vae/``, or a VAE
directory itself), else ``OUT/encoders``. Only the VAE is loaded (the text encoder, umT5-XXL for
real data, is not needed for pictures); it decodes with :meth:`FrozenEncoders.decode_video`'s
convention. Members are decoded with numpy ``allow_pickle=False`` and json only.

Drawing uses Pillow alone (no matplotlib). ``main(argv)`` returns 0 when the shard was read
(bad samples included) and 2 when it cannot be opened.
"""

from __future__ import annotations

import argparse
import io
import json
import re
import sys
import textwrap
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from awam_dist.config import Config, ModelConfig, load_config
from awam_dist.data.encoders import VideoDecoder
from awam_dist.data.sampler import HUMAN, ROBOT
from awam_dist.data.schema import KINDS, META, BadSample, clip_frames, extension, validate
from awam_dist.data.shard_format import ShardUnreadable, iter_shard
from awam_dist.data.stats import Normalizer, StatsError, load_stats
from awam_dist.data.targets import jet, render_heatmap

REPO = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = REPO / "configs" / "stage1_toy.yaml"
META_FIELDS = ("instruction", "dataset", "source", "embodiment", "fps", "frames")

CELL = 128  # pixel height of one picture cell
PAD = 6
LABEL_WIDTH = 190
CAPTION = 18  # pixel height of a cell caption
HISTORY_INK, FUTURE_INK, INK = (120, 120, 120), (0, 0, 0), (20, 20, 20)
LINE_COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
                (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]  # matplotlib's tab10


# ------------------------------------------------------------------------------------------------- locating things

def dataset_dir(shard: Path) -> Path:
    """``OUT/robot/x.tar`` -> ``OUT``."""
    return shard.resolve().parent.parent


def config_path(given: str | None, data_dir: Path) -> Path:
    """``--config``, else build.json's ``config`` (relative to cwd, the repository or OUT), else the toy config."""
    if given:
        return Path(given)
    build = data_dir / "build.json"
    if build.is_file():
        try:
            recorded = json.loads(build.read_text()).get("config")
        except (OSError, ValueError, AttributeError):
            recorded = None
        if isinstance(recorded, str) and recorded:
            for candidate in (Path(recorded), REPO / recorded, data_dir / recorded):
                if candidate.is_file():
                    return candidate
            print(f"warning: {build} names config {recorded!r}, which is not found; using {DEFAULT_CONFIG}")
    return DEFAULT_CONFIG


def vae_directory(given: str | None, data_dir: Path) -> Path | None:
    """The VAE folder: ``--encoders`` (holding ``vae/``, or a VAE folder itself), else ``OUT/encoders/vae``."""
    for root in ([Path(given)] if given else [data_dir / "encoders"]):
        for candidate in (root / "vae", root):
            if (candidate / "config.json").is_file():
                return candidate
    if given:
        print(f"warning: no VAE (config.json) under {given}; drawing false-colour latents")
    return None


def load_decoder(directory: Path | None, cfg: ModelConfig) -> VideoDecoder | None:
    if directory is None:
        return None
    try:
        return VideoDecoder(directory, cfg)
    except Exception as exc:  # a broken or mismatched VAE folder only costs the decoded pictures
        print(f"warning: cannot load the VAE from {directory} ({type(exc).__name__}: {exc}); "
              "drawing false-colour latents")
        return None


def load_normalizer(data_dir: Path, cfg: ModelConfig) -> Normalizer | None:
    path = data_dir / "stats.json"
    if not path.is_file():
        return None
    try:
        return Normalizer(load_stats(path), cfg)
    except StatsError as exc:
        print(f"warning: {exc}; normalised ranges are not printed")
        return None


# ---------------------------------------------------------------------------------------------------- reading

def sample_kind(members: dict, shard: Path) -> str:
    """The kind meta.json's ``source`` names, else the shard's folder name, else human (validate then says why)."""
    try:
        source = json.loads(members[META].decode("utf-8")).get("source")
    except Exception:
        source = None
    if source in KINDS:
        return source
    return shard.parent.name if shard.parent.name in KINDS else HUMAN


def value_range(a: np.ndarray) -> str:
    if a.size == 0:
        return "empty"
    if a.dtype.kind not in "biuf":
        return f"dtype kind '{a.dtype.kind}'"
    x = a.astype(np.float64)
    finite = np.isfinite(x)
    text = f"[{x[finite].min():.4g}, {x[finite].max():.4g}] mean {x[finite].mean():.4g}" if finite.any() else ""
    if not finite.all():
        text += f" ({int((~finite).sum())} NaN/inf)"
    return text


def describe_member(name: str, raw: bytes) -> str:
    """One line: the member's dtype, shape and range as stored (never unpickling)."""
    if extension(name) != "npy":
        return f"{name:<12} {len(raw)} bytes, not decoded" + ("" if extension(name) == "json" else " (not accepted)")
    try:
        a = np.load(io.BytesIO(raw), allow_pickle=False)
    except Exception as exc:
        return f"{name:<12} unreadable without pickle ({type(exc).__name__}: {exc})"
    if not isinstance(a, np.ndarray):
        return f"{name:<12} holds {type(a).__name__}, not an array"
    line = f"{name:<12} {a.dtype.name:<8} {str(list(a.shape)):<16} {value_range(a)}"
    if a.dtype == np.uint8 and a.size:
        line += f"  (/255: [{a.min() / 255:.3g}, {a.max() / 255:.3g}])"
    return line


def short(value) -> str:
    """A meta value in one short piece: frame lists as ranges, boolean lists as 1/0 strings."""
    if isinstance(value, list) and value and all(isinstance(v, bool) for v in value):
        return "".join("1" if v else "0" for v in value)
    if isinstance(value, list) and len(value) > 2 and all(isinstance(v, int) for v in value):
        if value == list(range(value[0], value[0] + len(value))):
            return f"{value[0]}..{value[-1]} ({len(value)})"
    text = json.dumps(value) if not isinstance(value, str) else repr(value)
    return text if len(text) <= 120 else text[:117] + "..."


def describe_meta(raw: bytes) -> list[str]:
    try:
        meta = json.loads(raw.decode("utf-8"))
    except Exception as exc:
        return [f"meta.json    unreadable ({type(exc).__name__}: {exc})"]
    if not isinstance(meta, dict):
        return [f"meta.json    holds {type(meta).__name__}, not an object"]
    lines = ["meta: " + "  ".join(f"{k}={short(meta[k])}" for k in META_FIELDS if k in meta)]
    extra = [k for k in meta if k not in META_FIELDS]
    if extra:
        lines.append("      " + "  ".join(f"{k}={short(meta[k])}" for k in extra))
    return lines


def normalised_ranges(sample: dict, normalizer: Normalizer | None) -> str | None:
    """The normalised action/state ranges (robot samples with statistics only)."""
    if normalizer is None or "action" not in sample:
        return None
    try:
        norm = normalizer({k: sample[k] for k in ("meta", "action", "state") if k in sample})
    except StatsError as exc:
        return f"normalised: {exc}"
    return "normalised: " + "  ".join(f"{k} [{float(norm[k].min()):.3g}, {float(norm[k].max()):.3g}]"
                                      for k in ("action", "state") if k in norm)


# ---------------------------------------------------------------------------------------------------- pictures

@lru_cache(maxsize=None)
def font(size: int = 13) -> ImageFont.ImageFont:
    return ImageFont.load_default(size=size)


def to_cell(picture: np.ndarray) -> Image.Image:
    """uint8 [h, w, 3] -> an image CELL pixels high (nearest when enlarging, so latent cells stay square)."""
    image = Image.fromarray(picture)
    width = max(1, round(image.width * CELL / image.height))
    resample = Image.NEAREST if CELL >= image.height else Image.BILINEAR
    return image.resize((width, CELL), resample)


def false_colour(latents: np.ndarray) -> np.ndarray:
    """[C, S, h, w] latents -> uint8 [S, h, w, 3]: channels 0-2, each min-max normalised over all slots."""
    x = latents[:3].astype(np.float64)
    if x.shape[0] < 3:
        x = np.concatenate([x, np.repeat(x[-1:], 3 - x.shape[0], axis=0)])
    low = x.min(axis=(1, 2, 3), keepdims=True)
    span = np.maximum(x.max(axis=(1, 2, 3), keepdims=True) - low, 1e-8)
    return np.rint((x - low) / span * 255).astype(np.uint8).transpose(1, 2, 3, 0)


def stored_frames(members: dict, cfg: ModelConfig) -> np.ndarray | None:
    """The optional ``frames.npy`` member (source frames kept by builders with random encoders), if well formed."""
    raw = members.get("frames.npy")
    if raw is None:
        return None
    try:
        frames = np.load(io.BytesIO(raw), allow_pickle=False)
    except Exception as exc:  # numpy raises several types for bad bytes
        print(f"  frames.npy unreadable ({type(exc).__name__}: {exc}); not shown")
        return None
    want = (clip_frames(cfg), cfg.image_height, cfg.image_width, 3)
    if frames.dtype != np.uint8 or frames.shape != want:
        print(f"  frames.npy is {frames.dtype} {list(frames.shape)}, expected uint8 {list(want)}; not shown")
        return None
    return frames


def frame_captions(meta: dict, first: int, count: int) -> list[str]:
    frames = meta.get("frames") if isinstance(meta.get("frames"), list) else []
    return [f"frame {frames[i]}" if i < len(frames) else f"#{i}" for i in range(first, first + count)]


def slot_captions(cfg: ModelConfig, first_slot: int, count: int) -> list[str]:
    captions = []
    for s in range(first_slot, first_slot + count):
        lo = 0 if s == 0 else (s - 1) * cfg.frames_per_slot + 1
        hi = 0 if s == 0 else s * cfg.frames_per_slot
        captions.append(f"slot {s} (f{lo})" if lo == hi else f"slot {s} (f{lo}-{hi})")
    return captions


def mark_peak(image: Image.Image, field: np.ndarray) -> None:
    """Ring the field's maximum (a white ring inside a black one, visible on any colour)."""
    y, x = np.unravel_index(int(np.argmax(field)), field.shape)
    sx, sy = image.width / field.shape[1], image.height / field.shape[0]
    cx, cy = (x + 0.5) * sx, (y + 0.5) * sy
    draw = ImageDraw.Draw(image)
    for radius, colour, width in ((9, (0, 0, 0), 4), (8, (255, 255, 255), 2)):
        draw.ellipse((cx - radius, cy - radius, cx + radius, cy + radius), outline=colour, width=width)


def afd_cells(afd: np.ndarray, meta: dict, cfg: ModelConfig) -> list[tuple[str, Image.Image, tuple]]:
    valid = meta.get("afd_valid") if isinstance(meta.get("afd_valid"), list) else None
    cells = []
    captions = frame_captions(meta, cfg.history_frames, len(afd))
    for t, field_t in enumerate(afd):
        image = to_cell(np.rint(jet(field_t) * 255).astype(np.uint8))
        peak = float(field_t.max())
        if peak > 0:
            mark_peak(image, field_t)
        note = " no field" if valid is not None and t < len(valid) and not valid[t] else f" max {peak:.2f}"
        cells.append((captions[t].replace("frame ", "f") + note, image, FUTURE_INK))
    return cells


def nice_ticks(low: float, high: float, count: int = 5) -> list[float]:
    raw = (high - low) / max(count - 1, 1)
    magnitude = 10 ** np.floor(np.log10(raw))
    step = next(m * magnitude for m in (1, 2, 2.5, 5, 10) if m * magnitude >= raw)
    first = np.ceil(low / step) * step
    return [float(v) for v in np.arange(first, high + step * 1e-6, step)]


def plot_actions(action: np.ndarray, width: int = 520, height: int = 2 * CELL + CAPTION) -> Image.Image:
    """A line plot of the [steps, dims] action chunk: one coloured line per dimension, axes, grid, legend."""
    image = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(image)
    left, right, top, bottom = 60, width - 70, 8, height - 34
    low, high = float(action.min()), float(action.max())
    margin = 0.05 * (high - low) if high > low else 1.0
    low, high = low - margin, high + margin
    steps = action.shape[0]

    def px(step, value):
        x = left + (right - left) * step / max(steps - 1, 1)
        return x, bottom - (bottom - top) * (value - low) / (high - low)

    for tick in nice_ticks(low, high):
        y = px(0, tick)[1]
        draw.line((left, y, right, y), fill=(225, 225, 225))
        draw.text((left - 6, y), f"{tick:.3g}", fill=INK, font=font(11), anchor="rm")
    for step in range(0, steps, max(1, steps // 12)):
        x = px(step, low)[0]
        draw.line((x, bottom, x, bottom + 4), fill=INK)
        draw.text((x, bottom + 6), str(step), fill=INK, font=font(11), anchor="mt")
    draw.rectangle((left, top, right, bottom), outline=INK)
    draw.text(((left + right) / 2, height - 2), "chunk step", fill=INK, font=font(12), anchor="mb")
    draw.text((4, (top + bottom) / 2), "raw", fill=INK, font=font(12), anchor="lm")
    for d in range(action.shape[1]):
        colour = LINE_COLOURS[d % len(LINE_COLOURS)]
        points = [px(s, float(action[s, d])) for s in range(steps)]
        draw.line(points, fill=colour, width=2)
        for x, y in points:
            draw.ellipse((x - 2, y - 2, x + 2, y + 2), fill=colour)
        y = top + 6 + 16 * d
        draw.line((right + 8, y, right + 26, y), fill=colour, width=3)
        draw.text((right + 30, y), f"a{d}", fill=INK, font=font(12), anchor="lm")
    return image


def state_cell(sample: dict, normalizer: Normalizer | None, height: int) -> Image.Image:
    """The proprio state as a small table: raw values and, with statistics, normalised ones."""
    state = sample["state"].numpy()
    norm = None
    if normalizer is not None:
        try:
            norm = normalizer({"meta": sample["meta"], "state": sample["state"]})["state"].numpy()
        except StatsError:
            norm = None
    columns = [("raw", state)] + ([("normalised", norm)] if norm is not None else [])
    image = Image.new("RGB", (60 + 100 * len(columns), height), "white")
    draw = ImageDraw.Draw(image)
    for c, (name, _) in enumerate(columns):
        draw.text((50 + 100 * (c + 1), 4), name, fill=HISTORY_INK, font=font(12), anchor="ra")
    for i in range(len(state)):
        y = 24 + 18 * i
        draw.text((8, y), f"s{i}", fill=INK, font=font(13))
        for c, (_, values) in enumerate(columns):
            draw.text((50 + 100 * (c + 1), y), f"{values[i]:.4f}", fill=INK, font=font(13), anchor="ra")
    return image


@dataclass
class Row:
    label: str  # may span lines
    cells: list[tuple[str, Image.Image, tuple]] = field(default_factory=list)  # (caption, picture, caption ink)


def picture_rows(sample: dict, cfg: ModelConfig, decoder: VideoDecoder | None,
                 normalizer: Normalizer | None) -> list[Row]:
    """The rows of one sample's PNG (see the module docstring)."""
    meta, rgb = sample["meta"], sample["rgb"].numpy()
    heat = sample["heat"].numpy() if "heat" in sample else None
    decoded, note = None, ""
    if decoder is not None:
        try:
            decoded = decoder.decode_clip(rgb, heat)
        except Exception as exc:  # a shape the VAE cannot take: show the latents instead
            note = f"\n(decode failed:\n{type(exc).__name__})"
    rows = []
    history = cfg.history_frames
    if "frames" in sample:
        frames = sample["frames"]
        rows.append(Row("RGB\nsource frames\n(frames.npy)\n(grey: history)",
                        [(c, to_cell(f), HISTORY_INK if i < history else FUTURE_INK)
                         for i, (c, f) in enumerate(zip(frame_captions(meta, 0, len(frames)), frames))]))
        if "afd" in sample:
            rendered = render_heatmap(frames[history:], sample["afd"].numpy())
            rows.append(Row("heat target\nR(I, F) of the\nsource frames",
                            [(c, to_cell(f), FUTURE_INK) for c, f in
                             zip(frame_captions(meta, history, len(rendered)), rendered)]))
    if decoded is not None:
        frames, heat_frames = decoded
        captions = frame_captions(meta, 0, len(frames))
        rows.append(Row(f"RGB\nVAE-decoded\n{len(frames)} frames\n(grey: history)",
                        [(c, to_cell(f), HISTORY_INK if i < history else FUTURE_INK)
                         for i, (c, f) in enumerate(zip(captions, frames))]))
    else:
        pictures = false_colour(rgb)
        rows.append(Row(f"RGB\nfalse-colour latents\nchannels 0-2\n(no VAE decoder){note}",
                        [(c, to_cell(p), HISTORY_INK if s < cfg.history_slots else FUTURE_INK)
                         for s, (c, p) in enumerate(zip(slot_captions(cfg, 0, len(pictures)), pictures))]))
    if "afd" in sample:
        rows.append(Row("afd\naffordance fields\njet, peak ringed", afd_cells(sample["afd"].numpy(), meta, cfg)))
    if heat is not None:
        if decoded is not None:
            captions = frame_captions(meta, history, len(heat_frames))
            rows.append(Row("heat\nVAE-decoded\nfuture frames", [(c, to_cell(f), FUTURE_INK)
                                                                for c, f in zip(captions, heat_frames)]))
        else:
            captions = slot_captions(cfg, cfg.history_slots, heat.shape[1])
            rows.append(Row(f"heat\nfalse-colour latents\nchannels 0-2\n(no VAE decoder){note}",
                            [(c, to_cell(p), FUTURE_INK) for c, p in zip(captions, false_colour(heat))]))
    if "action" in sample:
        plot = plot_actions(sample["action"].numpy())
        rows.append(Row(f"robot\naction chunk\n{sample['action'].shape[0]} x {sample['action'].shape[1]}, raw",
                        [("actions (raw, as stored)", plot, INK),
                         ("proprio state", state_cell(sample, normalizer, plot.height), INK)]))
    return rows


def compose(title: str, subtitle: str, rows: list[Row]) -> Image.Image:
    """Stack the rows under a title: a label column on the left, captioned cells to its right."""
    def row_width(row):
        return LABEL_WIDTH + sum(image.width + PAD for _, image, _ in row.cells) + PAD

    def row_height(row):
        return CAPTION + max(image.height for _, image, _ in row.cells) + 2 * PAD

    width = max(640, *(row_width(r) for r in rows))
    title_lines = textwrap.wrap(title or "(no instruction)", width=max(20, (width - 2 * PAD) // 10))
    title_height = PAD + 22 * len(title_lines) + 20 + PAD
    canvas = Image.new("RGB", (width, title_height + sum(row_height(r) for r in rows)), "white")
    draw = ImageDraw.Draw(canvas)
    draw.multiline_text((PAD, PAD), "\n".join(title_lines), fill=(0, 0, 0), font=font(18), spacing=4)
    draw.text((PAD, PAD + 22 * len(title_lines)), subtitle, fill=HISTORY_INK, font=font(13))
    y = title_height
    for row in rows:
        draw.line((0, y, width, y), fill=(200, 200, 200))
        draw.multiline_text((PAD, y + PAD + CAPTION), row.label, fill=INK, font=font(13), spacing=3)
        x = LABEL_WIDTH
        for caption, image, ink in row.cells:
            draw.text((x, y + PAD), caption, fill=ink, font=font(12))
            canvas.paste(image, (x, y + PAD + CAPTION))
            x += image.width + PAD
        y += row_height(row)
    return canvas


def render_sample(sample: dict, key: str, kind: str, cfg: ModelConfig, decoder: VideoDecoder | None,
                  normalizer: Normalizer | None) -> Image.Image:
    meta = sample["meta"]
    subtitle = "   ".join(f"{k}: {meta.get(k)}" for k in ("dataset", "embodiment", "task", "camera") if k in meta)
    return compose(str(meta.get("instruction", "")), f"{key}   ({kind})   {subtitle}",
                   picture_rows(sample, cfg, decoder, normalizer))


# -------------------------------------------------------------------------------------------------------- main

def safe_name(key: str) -> str:
    return re.sub(r"[^A-Za-z0-9_-]+", "_", key) or "sample"


def inspect_shard(shard: Path, out: Path, cfg: Config, decoder: VideoDecoder | None, normalizer: Normalizer | None,
                  limit: int | None = None) -> dict:
    """Print every sample of ``shard`` (up to ``limit``), write the good ones' PNGs; returns the counts."""
    counts = {"samples": 0, HUMAN: 0, ROBOT: 0, "bad": [], "pngs": [], "stopped": False}
    out.mkdir(parents=True, exist_ok=True)
    for ordinal, key, members, error in iter_shard(str(shard)):
        if limit is not None and counts["samples"] >= limit:
            counts["stopped"] = True
            break
        counts["samples"] += 1
        members = members or {}
        kind = sample_kind(members, shard)
        print(f"\n[{ordinal}] {key}  ({kind})")
        if META in members:
            for line in describe_meta(members[META]):
                print("  " + line)
        for name in sorted(members):
            if name != META:
                print("  " + describe_member(name, members[name]))
        try:
            if error is not None:
                raise BadSample(error, str(shard), key)
            sample = validate(members, cfg.model, kind, str(shard), key, cfg.data.affordance_optional)
        except BadSample as exc:
            print(f"  BAD: {exc}")
            counts["bad"].append((key, str(exc)))
            continue
        frames = stored_frames(members, cfg.model)
        if frames is not None:
            sample["frames"] = frames
        counts[kind] += 1
        ranges = normalised_ranges(sample, normalizer)
        if ranges:
            print("  " + ranges)
        path = out / f"{ordinal:04d}_{safe_name(key)}.png"
        render_sample(sample, key, kind, cfg.model, decoder, normalizer).save(path)
        counts["pngs"].append(path)
        print(f"  -> {path}")
    return counts


def print_summary(counts: dict, limit: int | None) -> None:
    good = counts[HUMAN] + counts[ROBOT]
    stopped = f" (stopped at --limit {limit})" if counts["stopped"] else ""
    print(f"\nsummary: {counts['samples']} samples read{stopped}: {good} good ({HUMAN} {counts[HUMAN]}, "
          f"{ROBOT} {counts[ROBOT]}), {len(counts['bad'])} bad; {len(counts['pngs'])} PNGs written")
    for key, reason in counts["bad"]:
        print(f"  bad sample {key}: {reason}")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("shard", type=Path, help="a webdataset .tar shard")
    parser.add_argument("--out", type=Path, help="where the PNGs go (default ./inspect/<shard stem>/)")
    parser.add_argument("--limit", type=int, help="read at most N samples")
    parser.add_argument("--config", help="model config for shapes (default: build.json's, else the toy config)")
    parser.add_argument("--encoders", help="frozen encoders directory with vae/ (default: <data set>/encoders)")
    args = parser.parse_args(argv)
    if args.limit is not None and args.limit < 1:
        parser.error("--limit must be at least 1")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    data_dir = dataset_dir(args.shard)
    config = config_path(args.config, data_dir)
    cfg = load_config(config)
    vae = vae_directory(args.encoders, data_dir)
    decoder = load_decoder(vae, cfg.model)
    normalizer = load_normalizer(data_dir, cfg.model)
    out = args.out or Path("inspect") / args.shard.stem
    print(f"shard {args.shard}\nconfig {config}\nVAE {vae if decoder else 'none: false-colour latents'}\n"
          f"stats {data_dir / 'stats.json' if normalizer else 'none'}\nPNGs into {out}")
    try:
        counts = inspect_shard(args.shard, out, cfg, decoder, normalizer, args.limit)
    except ShardUnreadable as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print_summary(counts, args.limit)
    return 0


if __name__ == "__main__":
    sys.exit(main())
