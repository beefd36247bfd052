"""Affordance targets: per-frame Scalar Affordance fields, the heatmap renderer and the clip filters.

The World's afd stream learns, for each of the T = 12 future frames of a clip, a Scalar
Affordance field F_t (H x W, values in [0, 1]); its heat stream learns the Affordance
Heatmap M_t = R(I_t, F_t) rendered from it. Data builders (MetaWorld, LeRobot, human video)
turn per-frame annotations of the task-relevant object / interaction region into those
targets with one call, :func:`build_fields`, and decide whether to keep a clip with the two
clip filters. Everything is plain numpy; fields are float32.

Pipeline of :func:`build_fields` (docs/design.md#affordance-targets):

1. **Alignment** (:func:`align_annotations`). Each clip frame takes the annotation whose
   time is nearest to its own, if it lies within ``align_tolerance`` median clip-frame
   spacings (inclusive; ties go to the earlier annotation). Times may be seconds or frame
   indices, as long as annotation and clip times use the same unit. One annotation may serve
   two clip frames when it lies exactly half-way between them. Frames left without one are
   gaps.
2. **Visible support** (:func:`visible_support`). Occlusion removes support, never adds it:
   a frame flag ``visible=False`` removes everything; a point is kept if its own flag
   allows, it lies in the frame and (given a visibility mask) its pixel is visible; a box is
   clipped to the frame and, given a visibility mask, replaced by the bounding box of its
   visible pixels (dropped if none is visible); a mask keeps only its visible pixels. The
   Gaussian spread of kept support is not cut by the visibility mask: it is a soft target
   around what is seen. Points and boxes outside the frame count as not visible.
3. **Rasterisation** (:func:`rasterize_support`). Point: isotropic Gaussian, sigma in pixels
   given per point (NaN = default) or ``point_sigma`` x frame diagonal (0.02, about 8 px at
   256 x 320). Box: an axis-aligned Gaussian centred on the box, sigma_x = ``box_sigma_scale``
   x (x1 - x0) and sigma_y likewise (0.25: the box edge sits at 2 sigma, value e^-2).
   Mask: the binary mask convolved with a separable Gaussian of ``mask_sigma`` x diagonal
   (zero outside the frame). Every sigma is at least ``min_sigma_px``. Elements combine by
   pixel-wise maximum (each element scaled to peak 1 first), so overlapping elements do not
   pile up; then the frame is **peak-normalised**: a non-empty frame's maximum is exactly 1.
   Pixel convention: (x, y) = (column, row) of a pixel centre, so pixel (j, i) is at
   x = j, y = i and the frame spans [-0.5, W - 0.5] x [-0.5, H - 0.5].
4. **Gaps** of 1 .. ``max_gap`` (2) consecutive unannotated frames between two frames with
   visible support are filled by linear interpolation at the frame times between the two
   annotation times. If both ends hold the same visible points and boxes (same element
   indices, no mask) their coordinates and sigmas are interpolated and rasterised; otherwise
   (masks, or elements appearing/disappearing) the two rasterised fields are blended and
   peak-normalised again. Longer gaps and gaps touching a clip edge stay empty (all zero) and
   are flagged. A **fully occluded** frame (an annotation with no visible support) is an
   observation of "no visible support": it stays empty, is flagged ``occluded``, is never
   filled, and cannot anchor an interpolation.

Heatmap renderer (:func:`render_heatmap`), the fixed M = R(I, F): a jet colormap (a
piecewise-linear formula, dark blue at 0 to dark red at 1) of F alpha-blended onto I with
alpha = ``alpha_max`` x F, rounded to uint8. R(I, 0) == I exactly for uint8 I.

Clip filters, each returning ``FilterResult(accepted, value, reason)``; a caller counts the
outcome of each clip in a :class:`FilterCounts`:

- **Camera shake** (:func:`camera_shake_filter`): the global translation between
  consecutive frames is estimated by phase correlation (numpy FFT, Hann window, parabolic
  sub-pixel peak) on grayscale frames block-averaged by ``motion_downsample``; the value is
  the **maximum** per-frame-pair translation magnitude over the clip, in pixels of the frames
  passed in; the clip is rejected when it exceeds ``max_camera_motion_px``.
- **Affordance outside the central 9/16 region** (:func:`central_region_filter`): the
  central region is the centre rectangle of ``central_fraction`` (3/4) of the width and the
  height. The statistic is the field's **peak** (argmax pixel) of each valid frame; the value
  is the fraction of valid frames whose peak lies outside, and the clip is rejected when it
  exceeds ``max_outside_fraction`` (0: any such frame rejects). A clip without any valid frame
  is rejected with its own reason, ``affordance_empty``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple, Sequence

import numpy as np

from awam_dist.config import TargetConfig  # noqa: F401 (settings of the builders' targets)


# ----------------------------------------------------------------------------- annotations


@dataclass
class FrameAnnotation:
    """The annotation of one source frame; any of points, boxes and mask may be given.

    time: the frame's time (seconds or frame index; the clip's frame times use the same unit).
    points: [N, 2] (x, y) pixel-centre coordinates; point_sigmas: [N] pixels (NaN = default);
    point_visible: [N] bool. boxes: [M, 4] (x0, y0, x1, y1); box_visible: [M] bool.
    mask: [H, W] bool region. visible: False if the whole annotation is occluded.
    visible_mask: [H, W] bool, True where the scene is visible (not occluded).
    """

    time: float
    points: np.ndarray | None = None
    point_sigmas: np.ndarray | None = None
    point_visible: np.ndarray | None = None
    boxes: np.ndarray | None = None
    box_visible: np.ndarray | None = None
    mask: np.ndarray | None = None
    visible: bool = True
    visible_mask: np.ndarray | None = None


@dataclass
class Support:
    """The visible support of one frame, resolved to pixels.

    points [N, 2] (x, y), point_sigmas [N] px, point_ids [N] (indices in the annotation);
    boxes [M, 4], box_ids [M]; mask [H, W] bool or None (no mask annotated).
    """

    points: np.ndarray
    point_sigmas: np.ndarray
    point_ids: np.ndarray
    boxes: np.ndarray
    box_ids: np.ndarray
    mask: np.ndarray | None = None

    @property
    def empty(self) -> bool:
        return len(self.points) == 0 and len(self.boxes) == 0 and (self.mask is None or not self.mask.any())


def frame_diagonal(height: int, width: int) -> float:
    return float(np.hypot(height, width))


def align_annotations(annotation_times: Sequence[float], frame_times: Sequence[float],
                      tolerance: float) -> np.ndarray:
    """For each clip frame, the index of the nearest annotation within ``tolerance``, else -1.

    annotation_times: [N]; frame_times: [T]; returns [T] int64. Ties go to the earlier
    annotation; the tolerance is inclusive.
    """
    frames = np.asarray(frame_times, dtype=np.float64).reshape(-1)
    times = np.asarray(annotation_times, dtype=np.float64).reshape(-1)
    if len(times) == 0:
        return np.full(len(frames), -1, dtype=np.int64)
    order = np.argsort(times, kind="stable")
    ordered = times[order]
    right = np.clip(np.searchsorted(ordered, frames, side="left"), 0, len(ordered) - 1)
    left = np.clip(right - 1, 0, len(ordered) - 1)
    d_left, d_right = np.abs(frames - ordered[left]), np.abs(ordered[right] - frames)
    nearest = np.where(d_right < d_left, right, left)
    distance = np.minimum(d_left, d_right)
    within = distance <= tolerance + 1e-9 * max(1.0, abs(tolerance))
    return np.where(within, order[nearest], -1).astype(np.int64)


def _in_frame(x: np.ndarray, y: np.ndarray, height: int, width: int) -> np.ndarray:
    return (x >= -0.5) & (x < width - 0.5) & (y >= -0.5) & (y < height - 0.5)


def _pixel(v: np.ndarray, size: int) -> np.ndarray:
    return np.clip(np.floor(np.asarray(v) + 0.5).astype(np.int64), 0, size - 1)


def visible_support(ann: FrameAnnotation, height: int, width: int, cfg: TargetConfig) -> Support:
    """The part of ``ann`` that is visible, as a :class:`Support` (rules in the module docstring)."""
    vis_mask = None if ann.visible_mask is None else np.asarray(ann.visible_mask, dtype=bool)
    if vis_mask is not None and vis_mask.shape != (height, width):
        raise ValueError(f"visible_mask has shape {vis_mask.shape}, expected {(height, width)}")

    points = np.zeros((0, 2)) if ann.points is None else np.asarray(ann.points, dtype=np.float64).reshape(-1, 2)
    default_sigma = max(cfg.point_sigma * frame_diagonal(height, width), cfg.min_sigma_px)
    sigmas = np.full(len(points), default_sigma)
    if ann.point_sigmas is not None:
        given = np.asarray(ann.point_sigmas, dtype=np.float64).reshape(-1)
        sigmas = np.where(np.isfinite(given), np.maximum(given, cfg.min_sigma_px), default_sigma)
    keep = np.full(len(points), bool(ann.visible))
    if ann.point_visible is not None:
        keep &= np.asarray(ann.point_visible, dtype=bool).reshape(-1)
    keep &= _in_frame(points[:, 0], points[:, 1], height, width)
    if vis_mask is not None and keep.any():
        keep[keep] = vis_mask[_pixel(points[keep, 1], height), _pixel(points[keep, 0], width)]

    boxes = np.zeros((0, 4)) if ann.boxes is None else np.asarray(ann.boxes, dtype=np.float64).reshape(-1, 4)
    box_ok = np.full(len(boxes), bool(ann.visible))
    if ann.box_visible is not None:
        box_ok &= np.asarray(ann.box_visible, dtype=bool).reshape(-1)
    kept_boxes, box_ids = [], []
    for i in np.flatnonzero(box_ok):
        x0, x1 = sorted(boxes[i, [0, 2]])
        y0, y1 = sorted(boxes[i, [1, 3]])
        if x1 < -0.5 or x0 > width - 0.5 or y1 < -0.5 or y0 > height - 0.5:
            continue
        x0, x1 = max(x0, -0.5), min(x1, width - 0.5)
        y0, y1 = max(y0, -0.5), min(y1, height - 0.5)
        if vis_mask is not None:
            c0, c1 = _pixel(x0, width), _pixel(x1, width)
            r0, r1 = _pixel(y0, height), _pixel(y1, height)
            seen = vis_mask[r0:r1 + 1, c0:c1 + 1]
            if not seen.any():
                continue
            if not seen.all():
                rows, cols = np.flatnonzero(seen.any(axis=1)), np.flatnonzero(seen.any(axis=0))
                x0, x1, y0, y1 = c0 + cols[0], c0 + cols[-1], r0 + rows[0], r0 + rows[-1]
        kept_boxes.append([x0, y0, x1, y1])
        box_ids.append(i)

    mask = None
    if ann.mask is not None:
        mask = np.asarray(ann.mask, dtype=bool)
        if mask.shape != (height, width):
            raise ValueError(f"mask has shape {mask.shape}, expected {(height, width)}")
        mask = mask & vis_mask if vis_mask is not None else mask.copy()
        if not ann.visible:
            mask[:] = False

    return Support(points=points[keep], point_sigmas=sigmas[keep], point_ids=np.flatnonzero(keep),
                   boxes=np.asarray(kept_boxes, dtype=np.float64).reshape(-1, 4),
                   box_ids=np.asarray(box_ids, dtype=np.int64), mask=mask)


# ----------------------------------------------------------------------------- rasterisation


def _gaussian_1d(size: int, centre: float, sigma: float) -> np.ndarray:
    return np.exp(-0.5 * ((np.arange(size) - centre) / sigma) ** 2)


def normalize_peak(field: np.ndarray) -> np.ndarray:
    """``field`` divided by its maximum (float32); an all-zero field stays zero."""
    peak = float(field.max()) if field.size else 0.0
    if peak <= 0.0:
        return np.zeros(field.shape, dtype=np.float32)
    return (field / peak).astype(np.float32)


def gaussian_blur(image: np.ndarray, sigma: float) -> np.ndarray:
    """[H, W] image convolved with an untruncated separable Gaussian; zero outside the frame.

    Each axis is one matrix product with the [n, n] Gaussian of index differences, which is
    exact and fast at the clip's frame size. Returns float64 [H, W] (unit-peak kernel).
    """
    h, w = image.shape
    rows = np.exp(-0.5 * ((np.arange(h)[:, None] - np.arange(h)[None, :]) / sigma) ** 2)
    cols = np.exp(-0.5 * ((np.arange(w)[:, None] - np.arange(w)[None, :]) / sigma) ** 2)
    return rows @ np.asarray(image, dtype=np.float64) @ cols.T


def rasterize_support(support: Support, height: int, width: int, cfg: TargetConfig) -> np.ndarray:
    """The peak-normalised field [H, W] float32 of one frame's visible support (zeros if empty)."""
    out = np.zeros((height, width), dtype=np.float64)
    for (x, y), sigma in zip(support.points, support.point_sigmas):
        np.maximum(out, np.outer(_gaussian_1d(height, y, sigma), _gaussian_1d(width, x, sigma)), out=out)
    for x0, y0, x1, y1 in support.boxes:
        sx = max(cfg.box_sigma_scale * (x1 - x0), cfg.min_sigma_px)
        sy = max(cfg.box_sigma_scale * (y1 - y0), cfg.min_sigma_px)
        gauss = np.outer(_gaussian_1d(height, (y0 + y1) / 2, sy), _gaussian_1d(width, (x0 + x1) / 2, sx))
        np.maximum(out, gauss, out=out)
    if support.mask is not None and support.mask.any():
        sigma = max(cfg.mask_sigma * frame_diagonal(height, width), cfg.min_sigma_px)
        blurred = gaussian_blur(support.mask, sigma)
        np.maximum(out, blurred / blurred.max(), out=out)
    return normalize_peak(out)


def rasterize(ann: FrameAnnotation, height: int, width: int, cfg: TargetConfig | None = None) -> np.ndarray:
    """The peak-normalised field [H, W] float32 of one annotation's visible support."""
    cfg = cfg or TargetConfig()
    return rasterize_support(visible_support(ann, height, width, cfg), height, width, cfg)


# ----------------------------------------------------------------------------- interpolation


def _same_elements(a: Support, b: Support) -> bool:
    return (a.mask is None and b.mask is None and np.array_equal(a.point_ids, b.point_ids)
            and np.array_equal(a.box_ids, b.box_ids))


def interpolate_supports(a: Support, b: Support, w: float) -> Support:
    """Coordinates and sigmas of ``a`` and ``b`` (same elements, no masks) mixed as (1 - w) a + w b."""
    if not _same_elements(a, b):
        raise ValueError("geometry interpolation needs the same visible points and boxes and no mask")
    return Support(points=(1 - w) * a.points + w * b.points,
                   point_sigmas=(1 - w) * a.point_sigmas + w * b.point_sigmas, point_ids=a.point_ids,
                   boxes=(1 - w) * a.boxes + w * b.boxes, box_ids=a.box_ids)


@dataclass
class FieldResult:
    """Fields of one clip and, per frame, where each came from. All arrays have length T.

    fields [T, H, W] float32 in [0, 1] (valid frames peak at exactly 1, others are zero);
    valid: has a field (annotated with visible support, or interpolated); annotated: aligned
    to an annotation; interpolated: filled across a short gap; occluded: annotated but with
    no visible support; unfilled: no annotation and not interpolated (long or edge gap);
    source: index of the aligned annotation, -1 for gaps.
    """

    fields: np.ndarray
    valid: np.ndarray
    annotated: np.ndarray
    interpolated: np.ndarray
    occluded: np.ndarray
    unfilled: np.ndarray
    source: np.ndarray

    @property
    def num_invalid(self) -> int:
        return int((~self.valid).sum())

    def counts(self) -> dict[str, int]:
        return {"frames": len(self.valid), "valid": int(self.valid.sum()), "invalid": self.num_invalid,
                "interpolated": int(self.interpolated.sum()), "occluded": int(self.occluded.sum()),
                "unfilled": int(self.unfilled.sum())}


def build_fields(annotations: Sequence[FrameAnnotation], frame_times: Sequence[float], height: int, width: int,
                 cfg: TargetConfig | None = None) -> FieldResult:
    """Align, rasterise, fill short gaps and flag the rest: the fields of T clip frames.

    annotations: per source frame, any order; frame_times: [T] times of the clip's frames
    (same unit as the annotations' times). Returns a :class:`FieldResult` with fields [T, H, W].
    """
    cfg = cfg or TargetConfig()
    times = np.asarray(frame_times, dtype=np.float64).reshape(-1)
    n = len(times)
    spacing = float(np.median(np.diff(times))) if n > 1 else 1.0
    source = align_annotations([a.time for a in annotations], times, cfg.align_tolerance * abs(spacing))

    fields = np.zeros((n, height, width), dtype=np.float32)
    annotated = source >= 0
    occluded = np.zeros(n, dtype=bool)
    supports: list[Support | None] = [None] * n
    for t in np.flatnonzero(annotated):
        support = visible_support(annotations[source[t]], height, width, cfg)
        if support.empty:
            occluded[t] = True
        else:
            supports[t] = support
            fields[t] = rasterize_support(support, height, width, cfg)
    anchor = annotated & ~occluded

    interpolated = np.zeros(n, dtype=bool)
    t = 0
    while t < n:
        if annotated[t]:
            t += 1
            continue
        end = t
        while end + 1 < n and not annotated[end + 1]:
            end += 1
        a, b = t - 1, end + 1
        if end - t + 1 <= cfg.max_gap and a >= 0 and b < n and anchor[a] and anchor[b]:
            ta, tb = annotations[source[a]].time, annotations[source[b]].time
            for g in range(t, end + 1):
                w = (times[g] - ta) / (tb - ta) if tb != ta else (g - a) / (b - a)
                w = float(np.clip(w, 0.0, 1.0))
                if _same_elements(supports[a], supports[b]):
                    fields[g] = rasterize_support(interpolate_supports(supports[a], supports[b], w), height, width,
                                                  cfg)
                else:
                    fields[g] = normalize_peak((1 - w) * fields[a].astype(np.float64) + w * fields[b])
                interpolated[g] = True
        t = end + 1

    return FieldResult(fields=fields, valid=anchor | interpolated, annotated=annotated, interpolated=interpolated,
                       occluded=occluded, unfilled=~annotated & ~interpolated, source=source)


# ----------------------------------------------------------------------------- heatmap renderer


def jet(values: np.ndarray) -> np.ndarray:
    """Jet colormap: [...] values in [0, 1] -> [..., 3] RGB float64 in [0, 1] (0: dark blue, 1: dark red)."""
    v = np.clip(np.asarray(values, dtype=np.float64), 0.0, 1.0)[..., None]
    return np.clip(1.5 - np.abs(4.0 * v - np.array([3.0, 2.0, 1.0])), 0.0, 1.0)


def render_heatmap(image: np.ndarray, field: np.ndarray, alpha_max: float = TargetConfig.alpha_max) -> np.ndarray:
    """The fixed Affordance Heatmap renderer M = R(I, F).

    image: [..., H, W, 3] uint8, or float in [0, 1]; field: [..., H, W] in [0, 1] (NaN -> 0).
    Returns uint8 [..., H, W, 3]: round(I + a (255 jet(F) - I)) with a = alpha_max F, where I is
    in 0..255. R(I, 0) == I exactly for uint8 I (and round(255 I) for float I).
    """
    image = np.asarray(image)
    if image.shape[-1] != 3:
        raise ValueError(f"image must end in 3 RGB channels, got shape {image.shape}")
    if image.dtype == np.uint8:
        base = image.astype(np.float64)
    else:
        base = np.clip(image.astype(np.float64), 0.0, 1.0) * 255.0
    f = np.clip(np.nan_to_num(np.asarray(field, dtype=np.float64)), 0.0, 1.0)
    alpha = alpha_max * f[..., None]
    out = base + alpha * (255.0 * jet(f) - base)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------- clip filters

ACCEPTED = "ok"
CAMERA_SHAKE = "camera_shake"
OFF_CENTRE = "affordance_off_centre"
NO_AFFORDANCE = "affordance_empty"


class FilterResult(NamedTuple):
    accepted: bool
    value: float  # the measured statistic
    reason: str  # ACCEPTED, or the rejection reason (a stable key for counting)


@dataclass
class FilterCounts:
    """Clip-filter outcomes a builder accumulates: record one result per clip."""

    clips: int = 0
    accepted: int = 0
    rejected: dict[str, int] = field(default_factory=dict)

    def accept(self) -> None:
        self.clips += 1
        self.accepted += 1

    def reject(self, reason: str) -> None:
        self.clips += 1
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def record(self, result: FilterResult) -> bool:
        """Count ``result``; returns whether the clip was accepted."""
        if result.accepted:
            self.accept()
        else:
            self.reject(result.reason)
        return result.accepted

    def merge(self, other: FilterCounts) -> None:
        self.clips += other.clips
        self.accepted += other.accepted
        for reason, count in other.rejected.items():
            self.rejected[reason] = self.rejected.get(reason, 0) + count

    def as_dict(self) -> dict[str, int]:
        out = {"clips": self.clips, "accepted": self.accepted, "rejected": sum(self.rejected.values())}
        out.update({f"rejected/{reason}": count for reason, count in sorted(self.rejected.items())})
        return out


def _grayscale(frames: np.ndarray) -> np.ndarray:
    """[T, H, W, 3] or [T, H, W] uint8 / float frames -> [T, H, W] float64 luma in [0, 1]."""
    frames = np.asarray(frames)
    scale = 255.0 if frames.dtype == np.uint8 else 1.0
    frames = frames.astype(np.float64) / scale
    if frames.ndim == 4:
        frames = frames @ np.array([0.299, 0.587, 0.114])
    if frames.ndim != 3:
        raise ValueError(f"frames must be [T, H, W, 3] or [T, H, W], got shape {frames.shape}")
    return frames


def _downsample(frames: np.ndarray, factor: int) -> np.ndarray:
    if factor <= 1:
        return frames
    t, h, w = frames.shape
    h, w = h // factor * factor, w // factor * factor
    return frames[:, :h, :w].reshape(t, h // factor, factor, w // factor, factor).mean(axis=(2, 4))


def _subpixel(left: float, centre: float, right: float) -> float:
    curvature = left - 2.0 * centre + right
    if curvature >= 0.0:
        return 0.0
    return float(np.clip(0.5 * (left - right) / curvature, -0.5, 0.5))


def estimate_translation(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Global translation (dx, dy) in pixels of the content from frame ``a`` to ``b`` ([H, W] each).

    Phase correlation: the normalised cross-power spectrum of the Hann-windowed, mean-removed
    frames is a delta at the shift; its peak is refined to sub-pixel by a parabola per axis.
    """
    h, w = a.shape
    window = np.outer(np.hanning(h), np.hanning(w))
    fa = np.fft.fft2((a - a.mean()) * window)
    fb = np.fft.fft2((b - b.mean()) * window)
    cross = fb * np.conj(fa)
    corr = np.real(np.fft.ifft2(cross / np.maximum(np.abs(cross), 1e-12)))
    py, px = np.unravel_index(int(np.argmax(corr)), corr.shape)
    dy = py + _subpixel(corr[(py - 1) % h, px], corr[py, px], corr[(py + 1) % h, px])
    dx = px + _subpixel(corr[py, (px - 1) % w], corr[py, px], corr[py, (px + 1) % w])
    if dy > h / 2:
        dy -= h
    if dx > w / 2:
        dx -= w
    return float(dx), float(dy)


def camera_motion(frames: np.ndarray, downsample: int = 1) -> np.ndarray:
    """Per consecutive frame pair, the estimated camera translation: [T - 1, 2] (dx, dy) in pixels
    of ``frames`` ([T, H, W, 3] or [T, H, W]), measured after block-averaging by ``downsample``."""
    gray = _downsample(_grayscale(frames), downsample)
    shifts = [estimate_translation(gray[t], gray[t + 1]) for t in range(len(gray) - 1)]
    return np.asarray(shifts, dtype=np.float64).reshape(-1, 2) * max(downsample, 1)


def camera_shake_filter(frames: np.ndarray, cfg: TargetConfig | None = None,
                        motion: np.ndarray | None = None) -> FilterResult:
    """Reject a clip whose largest per-frame camera translation exceeds ``max_camera_motion_px``.

    frames: [T, H, W, 3] or [T, H, W]. value: max over frame pairs of |(dx, dy)| in pixels. ``motion``: that
    per-pair magnitude [T - 1] measured otherwise (from camera poses or a gyroscope, data/sources/human.py),
    used instead of the frames' estimate.
    """
    cfg = cfg or TargetConfig()
    if motion is not None:
        value = float(np.max(motion)) if len(motion) else 0.0
    else:
        shifts = camera_motion(frames, cfg.motion_downsample)
        value = float(np.hypot(shifts[:, 0], shifts[:, 1]).max()) if len(shifts) else 0.0
    if value > cfg.max_camera_motion_px:
        return FilterResult(False, value, CAMERA_SHAKE)
    return FilterResult(True, value, ACCEPTED)


def central_mask(height: int, width: int, fraction: float = TargetConfig.central_fraction) -> np.ndarray:
    """[H, W] bool: pixels whose centre lies in the centre rectangle of ``fraction`` of each side."""
    def axis(n: int) -> np.ndarray:
        centre = np.arange(n) + 0.5
        return (centre >= (1 - fraction) / 2 * n) & (centre <= (1 + fraction) / 2 * n)
    return np.outer(axis(height), axis(width))


def peak_positions(fields: np.ndarray) -> np.ndarray:
    """[T, H, W] fields -> [T, 2] (x, y) integer pixel of each frame's maximum (first on ties)."""
    t, h, w = fields.shape
    flat = np.argmax(fields.reshape(t, -1), axis=1)
    return np.stack([flat % w, flat // w], axis=1)


def peak_distances(predicted: np.ndarray, target: np.ndarray, valid=None) -> list[float]:
    """The afd peak error: per frame whose target has a field (``valid`` and a positive maximum), the pixel
    distance between the peaks (:func:`peak_positions`) of the predicted and the target field. [T, H, W] each."""
    predicted, target = np.asarray(predicted), np.asarray(target)
    keep = target.reshape(len(target), -1).max(axis=1) > 0
    if valid is not None:
        keep &= np.asarray(valid, dtype=bool)
    if not keep.any():
        return []
    offsets = peak_positions(predicted[keep]) - peak_positions(target[keep])
    return [float(d) for d in np.hypot(offsets[:, 0], offsets[:, 1])]


def central_region_filter(fields: np.ndarray, valid: np.ndarray, cfg: TargetConfig | None = None) -> FilterResult:
    """Reject a clip whose affordance peaks outside the central region in too many valid frames.

    fields: [T, H, W]; valid: [T] bool. value: fraction of valid frames whose peak is outside
    (NaN, and reason ``affordance_empty``, when no frame is valid).
    """
    cfg = cfg or TargetConfig()
    fields = np.asarray(fields)
    valid = np.asarray(valid, dtype=bool)
    if not valid.any():
        return FilterResult(False, float("nan"), NO_AFFORDANCE)
    inside = central_mask(fields.shape[1], fields.shape[2], cfg.central_fraction)
    peaks = peak_positions(fields[valid])
    value = float(np.mean(~inside[peaks[:, 1], peaks[:, 0]]))
    if value > cfg.max_outside_fraction:
        return FilterResult(False, value, OFF_CENTRE)
    return FilterResult(True, value, ACCEPTED)


def apply_filters(frames: np.ndarray, fields: np.ndarray, valid: np.ndarray, cfg: TargetConfig | None = None,
                  counts: FilterCounts | None = None, motion: np.ndarray | None = None) -> FilterResult:
    """Both filters on one clip (camera shake first, from ``motion`` when given); the first rejection, else the
    last result. Records the clip's outcome once in ``counts`` when given.
    """
    result = camera_shake_filter(frames, cfg, motion)
    if result.accepted:
        result = central_region_filter(fields, valid, cfg)
    if counts is not None:
        counts.record(result)
    return result
