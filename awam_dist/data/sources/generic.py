"""The generic annotated-video format, for anyone's own human videos: one directory per clip.

    ROOT/<clip>/annotations.json     fps, instruction, per-frame points / boxes / polygons with visibility
    ROOT/<clip>/video.mp4            the frames (or ROOT/<clip>/frames/*.jpg|*.png, sorted by name)

``annotations.json`` is validated against ``generic_annotations.schema.json`` (JSON Schema 2020-12, beside this
module; docs/data.md#generic-annotated-video); a file that fails names itself and the failing key. Coordinates are
pixels of the clip's own frames. A frame's interaction region is the union of its visible points, boxes and
polygons (a polygon is filled as a mask); ``visible: false`` marks the frame occluded (an empty field, never
interpolated over). Frames without an entry are unannotated: gaps of at most ``data.targets.max_gap`` frames are
interpolated. With ``camera_poses`` the shake filter reads the camera's rotation (data/sources/human.py).
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np

from awam_dist.data.clips import Episode
from awam_dist.data.sampler import HUMAN
from awam_dist.data.sources.human import (
    AnnotationFormatError,
    Rescale,
    focal_px,
    image_frames,
    motion_from_poses,
    polygon_mask,
    read_json,
    video_frames,
)
from awam_dist.data.sources.lerobot import safe_name
from awam_dist.data.targets import FrameAnnotation

SCHEMA = Path(__file__).with_name("generic_annotations.schema.json")
NAME = "generic"


@lru_cache(maxsize=1)
def validator():
    import jsonschema

    schema = json.loads(SCHEMA.read_text())
    return jsonschema.Draft202012Validator(schema)


def validate(data, path: Path) -> None:
    """Raise :class:`AnnotationFormatError` for the first schema violation (its key path and message)."""
    errors = sorted(validator().iter_errors(data), key=lambda e: list(e.absolute_path))
    if errors:
        error = errors[0]
        key = "/".join(str(p) for p in error.absolute_path) or "<top level>"
        raise AnnotationFormatError(path, key, error.message)


def clips(root: Path) -> list[str]:
    """Clip directories under ``root`` (those holding annotations.json), sorted."""
    found = sorted(p.parent.relative_to(root).as_posix() for p in Path(root).glob("*/annotations.json"))
    if not found:
        raise AnnotationFormatError(root, "<clip>/annotations.json", "no clip directory found")
    return found


def frames_of(directory: Path, size: tuple[int, int]) -> tuple[np.ndarray, tuple[int, int]]:
    if (directory / "video.mp4").is_file():
        frames, source, _ = video_frames(directory / "video.mp4", size)
        return frames, source
    images = sorted([*directory.glob("frames/*.jpg"), *directory.glob("frames/*.png")])
    if not images:
        raise AnnotationFormatError(directory, "video.mp4 | frames/", "the clip has no frames")
    return image_frames(images, size)


def annotation(entry: dict, rescale: Rescale) -> FrameAnnotation:
    points = entry.get("points", [])
    boxes = entry.get("boxes", [])
    polygons = [p["points"] for p in entry.get("polygons", []) if p.get("visible", True)]
    mask = None
    if polygons:
        mask = polygon_mask([rescale.points(p) for p in polygons], *rescale.dst)
    return FrameAnnotation(
        time=float(entry["frame"]),
        points=rescale.points([[p["x"], p["y"]] for p in points]) if points else None,
        point_visible=np.array([p.get("visible", True) for p in points], bool) if points else None,
        point_sigmas=np.array([p.get("sigma", np.nan) * rescale.sx for p in points]) if points else None,
        boxes=rescale.boxes([[b["x0"], b["y0"], b["x1"], b["y1"]] for b in boxes]) if boxes else None,
        box_visible=np.array([b.get("visible", True) for b in boxes], bool) if boxes else None,
        mask=mask, visible=bool(entry.get("visible", True)))


def episode(root: Path, clip: str, size: tuple[int, int]) -> Episode:
    directory = Path(root) / clip
    path = directory / "annotations.json"
    data = read_json(path)
    validate(data, path)
    frames, source = frames_of(directory, size)
    rescale = Rescale(source, size)
    n = len(frames)
    entries = data["frames"]
    for i, entry in enumerate(entries):
        if entry["frame"] >= n:
            raise AnnotationFormatError(path, f"frames/{i}/frame", f"frame {entry['frame']} of a {n}-frame clip")
    motion = None
    if "camera_poses" in data:
        poses = np.asarray(data["camera_poses"], dtype=np.float64).reshape(-1, 4, 4)
        if len(poses) != n:
            raise AnnotationFormatError(path, "camera_poses", f"{len(poses)} poses for {n} frames")
        focal = data.get("focal_px", focal_px(source[1])) * rescale.sx
        motion = motion_from_poses(poses, focal)
    return Episode(name=safe_name(clip), kind=HUMAN, frames=frames, instruction=data["instruction"],
                   fps=float(data["fps"]), dataset=data.get("dataset", NAME),
                   embodiment=data.get("embodiment", "human"),
                   annotations=[annotation(e, rescale) for e in entries], meta={"clip": clip}, camera_motion=motion)
