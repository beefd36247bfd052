"""Ego4D Forecasting Hands & Objects: one episode per state-change clip of ``fho_scod_{split}.json``.

    ROOT/[v2/]annotations/fho_scod_{split}.json     clips: video_uid, clip_uid, pre_frame, pnr_frame, post_frame,
                                                    each {frame_number, width, height, bbox: [{object_type,
                                                    structured_noun, bbox: {x, y, width, height}}]}
    ROOT/[v2/]annotations/fho_hands_{split}.json    (optional) clips: clip_uid, frames: [{contact_frame: {frame,
                                                    boxes: [{"left_hand": [...]}, {"right_hand": [...]}]}, ...}]
    ROOT/[v2/]full_scale/<video_uid>.mp4            the canonical video (30 fps; frame_number counts in it; or
                                                    video_540ss/ or videos/)
    ROOT/[v2/]imu/<video_uid>.csv                   (optional) component_timestamp_ms, canonical_timestamp_ms,
                                                    gyro_x, gyro_y, gyro_z, accl_x, ...

The episode samples the canonical video every ``stride`` frames so that its 12 future frames can span
pre_frame .. post_frame (stride = ceil((post - pre) / 11)), from 8 strides before pre_frame to 4 after post_frame.
**Interaction region**: the ``object_of_change`` box at pre_frame, pnr_frame and post_frame (the frames between are
unannotated: those at most ``max_gap`` frames from two boxes are interpolated); at the hands file's contact_frame,
the hands' positions as points (a second cue). A hand entry is 2 numbers (a centre) or 4 (x, y, width, height,
Ego4D's box convention; the reference marks this unconfirmed, so both are read). Boxes are in the annotation's
``width`` x ``height`` pixels. **Camera motion**: where the video has an IMU file, the gyroscope (rad/s) integrated
between frames times the focal length of ``DEFAULT_HFOV_DEG`` (Ego4D gives no intrinsics); else from the frames.
The instruction names the object: "change the state of the <structured_noun>".
"""

from __future__ import annotations

import csv
import math
from functools import lru_cache
from pathlib import Path

import numpy as np

from awam_dist.data.clips import Episode
from awam_dist.data.sampler import HUMAN
from awam_dist.data.sources.human import (
    AnnotationFormatError,
    Rescale,
    box_from_xywh,
    focal_px,
    motion_from_gyro,
    need,
    read_json,
)
from awam_dist.data.sources.lerobot import LeRobotFormatError, decode_at, safe_name
from awam_dist.data.targets import FrameAnnotation

NAME = "ego4d_fho"
FPS = 30.0
MOMENTS = ("pre_frame", "pnr_frame", "post_frame")
VIDEO_DIRS = ("full_scale", "video_540ss", "videos")  # the Ego4D CLI's canonical-video folders (full and 540p)


def first_existing(root: Path, *relative: str) -> Path | None:
    for base in (Path(root) / "v2", Path(root)):
        for r in relative:
            if (base / r).exists():
                return base / r
    return None


def scod_files(root: Path) -> list[Path]:
    annotations = first_existing(root, "annotations")
    files = sorted(annotations.glob("fho_scod_*.json")) if annotations else []
    if not files:
        raise AnnotationFormatError(root, "[v2/]annotations/fho_scod_{split}.json", "none found")
    return files


@lru_cache(maxsize=2)  # a split's file, parsed once for all its clips
def scod_clips(path: Path) -> list[dict]:
    items = need(read_json(path), "clips", path, list)
    for i, clip in enumerate(items):
        where = f"{path} clips/{i}"
        need(clip, "video_uid", where, str)
        for moment in MOMENTS:
            frame = need(clip, moment, where, dict)
            for key in ("frame_number", "width", "height"):
                need(frame, key, f"{where}/{moment}", (int, float))
    return items


def clips(root: Path) -> list[str]:
    return [f"{path.stem.removeprefix('fho_scod_')}/{i}" for path in scod_files(root)
            for i in range(len(scod_clips(path)))]


def object_box(moment: dict, where: str) -> list[float] | None:
    for k, item in enumerate(moment.get("bbox") or []):
        if item.get("object_type") == "object_of_change":
            box = need(item, "bbox", f"{where}/bbox/{k}", dict)
            return box_from_xywh([need(box, key, f"{where}/bbox/{k}/bbox") for key in ("x", "y", "width", "height")])
    return None


def hand_points(moment: dict, where: str) -> np.ndarray:
    points = []
    for k, entry in enumerate(moment.get("boxes") or []):
        for value in entry.values():
            v = [float(x) for x in value]
            if len(v) == 2:
                points.append(v)
            elif len(v) == 4:
                points.append([v[0] + v[2] / 2, v[1] + v[3] / 2])
            else:
                raise AnnotationFormatError(where, f"boxes/{k}", f"{len(v)} numbers, expected 2 or 4")
    return np.array(points, dtype=np.float64).reshape(-1, 2)


@lru_cache(maxsize=2)
def hands_clips(path: Path) -> dict[str, list[dict]]:
    """The hands file's clips by clip_uid (parsed once per file)."""
    out: dict[str, list[dict]] = {}
    for c in need(read_json(path), "clips", path, list):
        out.setdefault(c.get("clip_uid"), []).append(c)
    return out


def contact(root: Path, split: str, clip: dict) -> tuple[int, np.ndarray] | None:
    """(contact frame number, hand points) of the hands file's item with this clip's pnr frame (or nearest)."""
    annotations = first_existing(root, "annotations")
    path = annotations / f"fho_hands_{split}.json" if annotations else None
    if path is None or not path.is_file():
        return None
    pnr = clip["pnr_frame"]["frame_number"]
    best = None
    for c in hands_clips(path).get(clip.get("clip_uid"), []):
        for k, item in enumerate(c.get("frames", [])):
            moment = item.get("contact_frame")
            if isinstance(moment, dict) and "frame" in moment:
                distance = abs(item.get("pnr_frame", {}).get("frame", pnr) - pnr)
                if best is None or distance < best[0]:
                    best = (distance, int(moment["frame"]), hand_points(moment, f"{path} frames/{k}/contact_frame"))
    return None if best is None else best[1:]


def gyro(path: Path) -> tuple[np.ndarray, np.ndarray]:
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        need_cols = ("canonical_timestamp_ms", "gyro_x", "gyro_y", "gyro_z")
        missing = [c for c in need_cols if c not in (reader.fieldnames or [])]
        if missing:
            raise AnnotationFormatError(path, missing[0], "column missing")
        rows = [[float(r[c]) for c in need_cols] for r in reader]
    data = np.array(rows, dtype=np.float64).reshape(-1, 4)
    return data[:, 0] / 1000.0, data[:, 1:]


def episode(root: Path, clip: str, size: tuple[int, int]) -> Episode:
    split, index = clip.split("/")
    path = first_existing(root, "annotations") / f"fho_scod_{split}.json"
    item = scod_clips(path)[int(index)]
    where = f"{path} clips/{index}"
    pre, post = (int(item[m]["frame_number"]) for m in ("pre_frame", "post_frame"))
    stride = max(1, math.ceil((post - pre) / 11))
    start = max(0, pre - 8 * stride)
    numbers = list(range(start, post + 4 * stride + 1, stride))
    video = first_existing(root, *(f"{d}/{item['video_uid']}.mp4" for d in VIDEO_DIRS))
    if video is None:
        raise AnnotationFormatError(root, f"[v2/]full_scale/{item['video_uid']}.mp4", "video missing")
    try:
        frames = decode_at(video, np.array(numbers) / FPS, FPS, numbers[0] / FPS, (numbers[-1] + 1) / FPS, size)
    except LeRobotFormatError as exc:
        raise AnnotationFormatError(video, "<video>", str(exc)) from None
    source = (int(item["pnr_frame"]["height"]), int(item["pnr_frame"]["width"]))
    rescale = Rescale(source, size)
    annotations = []
    noun = "object"
    for moment in MOMENTS:
        box = object_box(item[moment], f"{where}/{moment}")
        if box is not None:
            t = (int(item[moment]["frame_number"]) - start) / stride
            annotations.append(FrameAnnotation(time=t, boxes=rescale.boxes(box)))
            noun = next((b.get("structured_noun") for b in item[moment]["bbox"]
                         if b.get("object_type") == "object_of_change" and b.get("structured_noun")), noun)
    touch = contact(root, split, item)
    if touch is not None and len(touch[1]):
        annotations.append(FrameAnnotation(time=(touch[0] - start) / stride, points=rescale.points(touch[1])))
    motion = None
    imu = first_existing(root, f"imu/{item['video_uid']}.csv")
    if imu is not None:
        times, rates = gyro(imu)
        motion = motion_from_gyro(times, rates, np.array(numbers) / FPS, focal_px(size[1]))
    return Episode(name=safe_name(f"{item['video_uid']}-{pre}"), kind=HUMAN, frames=frames,
                   instruction=f"change the state of the {str(noun).split('_(')[0].replace('_', ' ')}",
                   fps=FPS / stride, dataset=NAME, embodiment="human", annotations=annotations,
                   meta={"clip": clip, "video_uid": item["video_uid"], "stride": stride}, camera_motion=motion)
