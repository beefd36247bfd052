"""MECCANO: one episode per action segment.

    ROOT/frames/<video_id>/00001.jpg                       5-digit frame numbers, 12 fps
    ROOT/MECCANO_{train,val,test}_actions.csv              video_id, action_id, action_name, start_frame, end_frame
                                                           (any CSV whose name holds "action" and the split)
                                                           (with a header, or without one as PySlowFast writes it;
                                                           frames written as 00010.jpg or 10)
    ROOT/instances_meccano_{train,val,test}.json           COCO active objects: images, annotations[].bbox [x, y, w, h]
    ROOT/*hand*.csv                                        VGG Image Annotator hands, when present: filename,
                                                           region_count, region_shape_attributes, region_attributes

An image's frame is read from its ``file_name`` (``<video>_<frame>.jpg`` or ``<video>/<frame>.jpg``, both accepted:
the pattern is unconfirmed). **Interaction region**: the centre of the active-object box; with several boxes, the
one nearest a hand (the hand boxes of the VIA files), else the first box by annotation id. A frame of the segment
without an active-object box is unannotated. MECCANO has no camera: shake is estimated from the frames. The
instruction is the action's name with underscores as spaces ("take screwdriver").
"""

from __future__ import annotations

import csv
import json
import re
from functools import lru_cache
from pathlib import Path

import numpy as np

from awam_dist.data.clips import Episode
from awam_dist.data.sampler import HUMAN
from awam_dist.data.sources.human import AnnotationFormatError, Rescale, box_from_xywh, image_frames, need, read_json
from awam_dist.data.sources.lerobot import safe_name
from awam_dist.data.targets import FrameAnnotation

NAME = "meccano"
FPS = 12.0
ACTION_COLUMNS = ("video_id", "action_id", "action_name", "start_frame", "end_frame")
FILE_FRAME = re.compile(r"(\d+)[_/](\d+)\.(jpg|png)$")


def frame_index(text: str, path: Path, key: str) -> int:
    match = re.fullmatch(r"(\d+)(\.jpg|\.png)?", str(text).strip())
    if match is None:
        raise AnnotationFormatError(path, key, f"{text!r} is not a frame number")
    return int(match.group(1))


@lru_cache(maxsize=4)  # each split's files are parsed once for all its segments
def actions(path: Path) -> list[dict]:
    with path.open(newline="") as f:
        rows = [r for r in csv.reader(f) if r]
    if rows and [c.strip().lower() for c in rows[0][:5]] == list(ACTION_COLUMNS):
        rows = rows[1:]
    out = []
    for i, row in enumerate(rows):
        if len(row) < 5:
            raise AnnotationFormatError(path, f"row {i}", f"{len(row)} columns, expected {', '.join(ACTION_COLUMNS)}")
        out.append({"video": row[0].strip().zfill(4), "action": row[2].strip(),
                    "start": frame_index(row[3], path, f"row {i} start_frame"),
                    "end": frame_index(row[4], path, f"row {i} end_frame")})
    return out


SPLITS = ("train", "val", "test")


def split_of(path: Path) -> str | None:
    return next((s for s in SPLITS if s in path.stem.lower()), None)


def action_files(root: Path) -> dict[str, Path]:
    """split -> its actions CSV (a CSV whose name holds 'action' and the split, e.g. MECCANO_train_actions.csv)."""
    files = {split_of(f): f for f in sorted(Path(root).glob("*.csv")) if "action" in f.stem.lower() and split_of(f)}
    if not files:
        raise AnnotationFormatError(root, "MECCANO_{split}_actions.csv", "none found")
    return files


def clips(root: Path) -> list[str]:
    return [f"{split}/{i}" for split, f in action_files(root).items() for i in range(len(actions(f)))]


@lru_cache(maxsize=2)
def active_objects(path: Path) -> dict[tuple[str, int], list[list[float]]]:
    """(video, frame) -> active-object boxes (x0, y0, x1, y1), in annotation id order."""
    data = read_json(path)
    images = {}
    for i, image in enumerate(need(data, "images", path, list)):
        name = str(need(image, "file_name", f"{path} images/{i}"))
        match = FILE_FRAME.search(name)
        if match is None:
            raise AnnotationFormatError(path, f"images/{i}/file_name", f"{name!r} is not <video>_<frame>.jpg")
        images[need(image, "id", f"{path} images/{i}")] = (match.group(1).zfill(4), int(match.group(2)))
    boxes: dict = {}
    for i, a in enumerate(sorted(need(data, "annotations", path, list), key=lambda a: a.get("id", 0))):
        image = need(a, "image_id", f"{path} annotations/{i}")
        bbox = need(a, "bbox", f"{path} annotations/{i}", list)
        if image not in images or len(bbox) != 4:
            raise AnnotationFormatError(path, f"annotations/{i}", "bbox [x, y, w, h] of a listed image expected")
        boxes.setdefault(images[image], []).append(box_from_xywh(bbox))
    return boxes


@lru_cache(maxsize=2)
def hands(path: Path) -> dict[tuple[str, int], list[np.ndarray]]:
    """(video, frame) -> hand box centres from a VGG Image Annotator CSV."""
    out: dict = {}
    with path.open(newline="") as f:
        for i, row in enumerate(csv.DictReader(f)):
            for key in ("filename", "region_shape_attributes"):
                if key not in row:
                    raise AnnotationFormatError(path, key, "column missing")
            match = FILE_FRAME.search(row["filename"])
            shape = json.loads(row["region_shape_attributes"] or "{}")
            if match is None or not shape:
                continue
            if not {"x", "y", "width", "height"} <= shape.keys():
                raise AnnotationFormatError(path, f"row {i} region_shape_attributes", "a rect x, y, width, height")
            centre = np.array([shape["x"] + shape["width"] / 2, shape["y"] + shape["height"] / 2], dtype=np.float64)
            out.setdefault((match.group(1).zfill(4), int(match.group(2))), []).append(centre)
    return out


def chosen_point(boxes: list[list[float]], hand_centres: list[np.ndarray]) -> np.ndarray:
    centres = np.array([[(b[0] + b[2]) / 2, (b[1] + b[3]) / 2] for b in boxes])
    if len(centres) == 1 or not hand_centres:
        return centres[0]
    distance = np.linalg.norm(centres[:, None] - np.stack(hand_centres)[None], axis=2).min(axis=1)
    return centres[int(np.argmin(distance))]


def episode(root: Path, clip: str, size: tuple[int, int]) -> Episode:
    split, index = clip.split("/")
    root = Path(root)
    action = actions(action_files(root)[split])[int(index)]
    coco = [f for f in sorted(root.glob("instances*.json")) if split_of(f) == split]
    if not coco:
        raise AnnotationFormatError(root, f"instances_meccano_{split}.json", "missing")
    objects = active_objects(coco[0])
    hand_boxes: dict = {}
    for hand_file in sorted(root.glob("*[Hh]and*.csv")):  # (video, frame) keys: the files of every split together
        for key, centres in hands(hand_file).items():
            hand_boxes.setdefault(key, []).extend(centres)
    video, numbers = action["video"], list(range(action["start"], action["end"] + 1))
    paths = [root / "frames" / video / f"{n:05d}.jpg" for n in numbers]
    missing = [p for p in paths if not p.is_file()]
    if missing:
        raise AnnotationFormatError(missing[0], "<frame>", f"missing ({len(missing)} frames of the segment)")
    frames, source = image_frames(paths, size)
    rescale = Rescale(source, size)
    annotations = []
    for t, n in enumerate(numbers):
        boxes = objects.get((video, n))
        if boxes:
            point = chosen_point(boxes, hand_boxes.get((video, n), []))
            annotations.append(FrameAnnotation(time=float(t), points=rescale.points(point)))
    return Episode(name=safe_name(f"{video}-{action['start']:05d}-{action['end']:05d}"), kind=HUMAN, frames=frames,
                   instruction=action["action"].replace("_", " "), fps=FPS, dataset=NAME, embodiment="human",
                   annotations=annotations,
                   meta={"clip": clip, "video": video, "source_frames": [numbers[0], numbers[-1]]})
