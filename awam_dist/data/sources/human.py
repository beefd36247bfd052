"""What the human-video readers share: clear format errors, frames at the model's size, annotations moved to that
size, and camera motion from a source's camera poses or gyroscope instead of the frames.

Every reader (``epic_visor``, ``ego4d_fho``, ``hoi4d``, ``h2o``, ``meccano``, ``generic``) lists its clips with
``clips(root)`` and makes one :class:`~awam_dist.data.clips.Episode` per clip with ``episode(root, clip, size)``;
tools/build_human.py writes their shards. A reader reads one clip at a time, so memory stays at one clip's frames
at the model's size whatever the data set's size.

**Coordinates.** Annotations are in the source's pixels; :class:`Rescale` maps them to the model's frame size
(the whole frame is resized, no crop), with the pixel-centre convention of data/targets.py (x' = (x + 0.5) s - 0.5).
Masks are resized by area (a pixel of the model's frame is in the mask when at least half of it is).

**Camera motion** (the camera-shake filter of data/targets.py, in pixels per frame at the model's size). Where a
source has camera-to-world poses (HOI4D, H2O, a generic clip's ``camera_poses``) or a gyroscope (Ego4D IMU), the
motion between two frames is the rotation angle between them times the focal length in pixels of the model's
frame: a pure rotation moves the image by about f * angle, and hand-held egocentric shake is mostly rotation
(translation moves the image by f * t / depth, unknown without depth, and is left out). The focal length comes from
the source's intrinsics where it has them, else from ``DEFAULT_HFOV_DEG``. A clip without either keeps the
frame-based estimate (phase correlation), and the build report counts which one each clip used.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from awam_dist.data.sources.lerobot import resize_frames

# a wide egocentric camera (GoPro-like) when a source gives no intrinsics: f = (W / 2) / tan(hfov / 2)
DEFAULT_HFOV_DEG = 90.0


class AnnotationFormatError(ValueError):
    """A source file that cannot be read as its format says: the message names the file and the key."""

    def __init__(self, path: Path | str, key: str, problem: str):
        super().__init__(f"{path}: {key}: {problem}")
        self.path, self.key = str(path), key


def need(mapping, key: str, path: Path | str, kind: type | tuple[type, ...] | None = None):
    """``mapping[key]``, or an :class:`AnnotationFormatError` naming the file and the key."""
    if not isinstance(mapping, dict) or key not in mapping:
        raise AnnotationFormatError(path, key, "missing")
    value = mapping[key]
    if kind is not None and not isinstance(value, kind):
        raise AnnotationFormatError(path, key, f"expected {kind}, got {type(value).__name__}")
    return value


def read_json(path: Path):
    try:
        return json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise AnnotationFormatError(path, "<file>", f"not readable as JSON ({exc})") from None


def numbers(path: Path, count: int | tuple[int, ...], key: str = "<numbers>") -> np.ndarray:
    """The whitespace-separated numbers of a text file (H2O's per-frame files), checked to be ``count`` many."""
    try:
        values = np.array(Path(path).read_text().split(), dtype=np.float64)
    except (OSError, ValueError) as exc:
        raise AnnotationFormatError(path, key, f"not a list of numbers ({exc})") from None
    allowed = (count,) if isinstance(count, int) else count
    if len(values) not in allowed:
        raise AnnotationFormatError(path, key, f"{len(values)} numbers, expected {' or '.join(map(str, allowed))}")
    return values


class Rescale:
    """Source pixels (``src`` = (height, width)) to the model's frame (``dst``), the whole frame resized."""

    def __init__(self, src: tuple[int, int], dst: tuple[int, int]):
        self.src, self.dst = tuple(src), tuple(dst)
        self.sy, self.sx = dst[0] / src[0], dst[1] / src[1]

    def points(self, xy) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        return np.stack([(xy[:, 0] + 0.5) * self.sx - 0.5, (xy[:, 1] + 0.5) * self.sy - 0.5], axis=1)

    def boxes(self, boxes) -> np.ndarray:
        """[M, 4] (x0, y0, x1, y1) box edges: scaled as edges (x' = x s)."""
        b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        return b * np.array([self.sx, self.sy, self.sx, self.sy])

    def mask(self, mask: np.ndarray) -> np.ndarray:
        if mask.shape != self.src:
            raise ValueError(f"mask of shape {mask.shape}, frames are {self.src}")
        m = torch.from_numpy(np.ascontiguousarray(mask, dtype=np.float32))[None, None]
        return (F.interpolate(m, size=self.dst, mode="area")[0, 0] >= 0.5).numpy()

    def frames(self, frames: np.ndarray) -> np.ndarray:
        return resize_frames(np.asarray(frames, dtype=np.uint8), *self.dst)


def box_from_xywh(box) -> list[float]:
    x, y, w, h = (float(v) for v in box)
    return [x, y, x + w, y + h]


def polygon_mask(polygons, height: int, width: int) -> np.ndarray:
    """[H, W] bool: the union of polygons (lists of [x, y] pixel coordinates) filled."""
    from PIL import Image, ImageDraw

    image = Image.new("1", (width, height), 0)
    draw = ImageDraw.Draw(image)
    for polygon in polygons:
        points = [(float(x), float(y)) for x, y in polygon]
        if len(points) >= 3:
            draw.polygon(points, fill=1)
    return np.asarray(image, dtype=bool)


def dilate(mask: np.ndarray, pixels: int) -> np.ndarray:
    """A bool mask grown by ``pixels`` (a square structuring element)."""
    if pixels <= 0:
        return mask.copy()
    m = torch.from_numpy(np.ascontiguousarray(mask, dtype=np.float32))[None, None]
    return (F.max_pool2d(m, 2 * pixels + 1, stride=1, padding=pixels)[0, 0] > 0).numpy()


def focal_px(width: int, hfov_deg: float = DEFAULT_HFOV_DEG) -> float:
    return (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)


def rotation_angles(c2w: np.ndarray) -> np.ndarray:
    """[N, 4, 4] (or [N, 3, 3]) camera-to-world poses -> [N - 1] rotation angle (radians) between consecutive
    frames."""
    r = np.asarray(c2w, dtype=np.float64)[:, :3, :3]
    relative = np.einsum("nji,njk->nik", r[:-1], r[1:])  # R_a^T R_b
    cos = (np.trace(relative, axis1=1, axis2=2) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


def motion_from_poses(c2w: np.ndarray, focal: float) -> np.ndarray:
    """Per consecutive frame pair, the image motion in pixels that the camera's rotation causes: f * angle."""
    return focal * rotation_angles(c2w)


def motion_from_gyro(times_s: np.ndarray, gyro: np.ndarray, frame_times_s: np.ndarray, focal: float) -> np.ndarray:
    """Per consecutive frame pair, f * the angle the gyroscope (rad/s, [M, 3] at ``times_s``) integrates to
    between the two frame times (trapezoids on |omega|, resampled at the IMU's own times)."""
    times_s, rate = np.asarray(times_s, dtype=np.float64), np.linalg.norm(np.asarray(gyro, np.float64), axis=1)
    order = np.argsort(times_s)
    times_s, rate = times_s[order], rate[order]
    out = []
    for a, b in zip(frame_times_s[:-1], frame_times_s[1:], strict=True):
        inside = (times_s > a) & (times_s < b)
        t = np.concatenate([[a], times_s[inside], [b]])
        w = np.interp(t, times_s, rate)
        out.append(float(np.sum((w[1:] + w[:-1]) * np.diff(t) / 2.0)))
    return focal * np.asarray(out)



def video_frames(path: Path, size: tuple[int, int]) -> tuple[np.ndarray, tuple[int, int], float]:
    """Every frame of a video (PyAV), each resized to ``size`` as it is decoded: (uint8 [N, H, W, 3], the source
    (height, width), the stream's frame rate)."""
    import av

    try:
        container = av.open(str(path))
    except (av.FFmpegError, OSError) as exc:
        raise AnnotationFormatError(path, "<video>", f"cannot be opened ({exc})") from None
    out, source = [], None
    with container:
        if not container.streams.video:
            raise AnnotationFormatError(path, "<video>", "no video stream")
        stream = container.streams.video[0]
        fps = float(stream.average_rate or stream.guessed_rate or 0.0)
        try:
            for frame in container.decode(stream):
                rgb = frame.to_ndarray(format="rgb24")
                source = rgb.shape[:2]
                out.append(resize_frames(rgb[None], *size)[0])
        except av.FFmpegError as exc:
            raise AnnotationFormatError(path, "<video>", f"cannot be decoded ({exc})") from None
    if not out:
        raise AnnotationFormatError(path, "<video>", "no frames")
    return np.stack(out), source, fps


def image_frames(paths: list[Path], size: tuple[int, int]) -> tuple[np.ndarray, tuple[int, int]]:
    """Image files (JPEG or PNG), each read and resized in turn: (uint8 [N, H, W, 3], the source (height, width))."""
    from PIL import Image, UnidentifiedImageError

    out, source = [], None
    for path in paths:
        try:
            with Image.open(path) as image:
                rgb = np.array(image.convert("RGB"))
        except (OSError, UnidentifiedImageError) as exc:
            raise AnnotationFormatError(path, "<image>", f"cannot be read ({exc})") from None
        if source is not None and rgb.shape[:2] != source:
            raise AnnotationFormatError(path, "<image>", f"{rgb.shape[:2]} pixels, the clip's other frames {source}")
        source = rgb.shape[:2]
        out.append(resize_frames(rgb[None], *size)[0])
    if not out:
        raise AnnotationFormatError(paths[0].parent if paths else "<frames>", "<frames>", "no frames")
    return np.stack(out), source

