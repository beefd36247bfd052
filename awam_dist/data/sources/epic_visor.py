"""EPIC-KITCHENS VISOR (sparse annotations): one episode per video subsequence.

    ROOT/GroundTruth-SparseAnnotations/annotations/{train,val}/PXX_YY.json
    ROOT/GroundTruth-SparseAnnotations/rgb_frames/{train,val}/PXX/PXX_YY.zip    PXX_YY_frame_0000000128.jpg

Each JSON has ``video_annotations``: entries with ``image`` {``name``, ``subsequence``, ``video``} and
``annotations`` (masks as polygon ``segments``; hands are named ``left hand`` / ``right hand`` and carry
``in_contact_object``: the id of the contacted mask, or ``hand-not-in-contact``, ``none-of-the-above``,
``inconclusive``, ``glove-not-in-contact``). The entries of one ``subsequence``, in frame order, are an episode; its
frames are the annotated frames (VISOR annotates a subsequence sparsely, so the episode is at the annotation rate:
fps = the video's 50 or 60 (a 3-digit video suffix: 50, 2 digits: 60) over the median frame gap).

**Interaction region**: the part of the contacted object's mask that touches a hand in contact: the object mask
inside the hand mask dilated by ``CONTACT_DILATION`` of the frame diagonal (a few pixels at 1920 x 1080: masks
of touching objects meet at the hand's edge). A frame where no hand is in contact with an object (every hand
``hand-not-in-contact`` or one of the other codes, or no hand) is annotated as occluded: an empty field. The
instruction names the contacted object ("interact with the <name>"): VISOR has no narrations (EPIC-KITCHENS'
narrations are separate files).

**Camera motion**: VISOR has no camera. Where EPIC-Fields covers the video (``ROOT/EPIC-Fields/PXX_YY.json``, or
``epic_fields/``; whether it covers every VISOR video is unconfirmed), its per-frame world-to-camera rotations
(``images``: a list of ``[qw, qx, qy, qz, tx, ty, tz, frame_name]`` or a dict of ``frame_name: [qw, ..., tz]``;
both README versions are read) and its ``camera`` focal length give the shake filter the camera's rotation, when
every frame of the episode has a pose; otherwise motion is estimated from the frames.
"""

from __future__ import annotations

import io
import re
import zipfile
from functools import lru_cache
from pathlib import Path

import numpy as np

from awam_dist.data.clips import Episode
from awam_dist.data.sampler import HUMAN
from awam_dist.data.sources.human import (
    AnnotationFormatError,
    Rescale,
    dilate,
    motion_from_poses,
    need,
    polygon_mask,
    read_json,
)
from awam_dist.data.sources.lerobot import safe_name
from awam_dist.data.targets import FrameAnnotation

NAME = "epic_visor"
SPARSE = Path("GroundTruth-SparseAnnotations")
CONTACT_DILATION = 0.005  # of the frame diagonal: 11 px at 1920 x 1080
NOT_IN_CONTACT = {"hand-not-in-contact", "none-of-the-above", "inconclusive", "glove-not-in-contact"}
FRAME = re.compile(r"_frame_(\d{10})\.(jpg|png)$")


def video_fps(video: str) -> float:
    """50 fps, or 60 for the video ids with a 2-digit suffix (P01_01 is 60, P01_101 is 50)."""
    return 60.0 if len(video.split("_")[-1]) == 2 else 50.0


def annotation_files(root: Path) -> list[Path]:
    files = sorted((Path(root) / SPARSE / "annotations").glob("*/P*_*.json"))
    if not files:
        raise AnnotationFormatError(Path(root) / SPARSE / "annotations", "{train,val}/PXX_YY.json", "none found")
    return files


@lru_cache(maxsize=2)  # one video's file, read once for its subsequences
def entries(path: Path) -> list[dict]:
    data = read_json(path)
    items = need(data, "video_annotations", path, list)
    for i, item in enumerate(items):
        image = need(item, "image", path, dict)
        for key in ("name", "subsequence", "video"):
            need(image, key, f"{path} video_annotations/{i}/image", str)
        need(item, "annotations", f"{path} video_annotations/{i}", list)
    return items


def clips(root: Path) -> list[str]:
    """``split/video/subsequence`` of every annotated subsequence."""
    out = []
    for path in annotation_files(root):
        for sub in sorted({e["image"]["subsequence"] for e in entries(path)}):
            out.append(f"{path.parent.name}/{path.stem}/{sub}")
    return out


def frame_number(name: str, path: Path) -> int:
    match = FRAME.search(name)
    if match is None:
        raise AnnotationFormatError(path, "image/name", f"{name!r} is not PXX_YY_frame_<10 digits>.jpg")
    return int(match.group(1))


def interaction(item: dict, height: int, width: int, path: Path) -> np.ndarray | None:
    """The contacted objects' mask pixels touching a hand in contact, [H, W] bool at the source size; None when no
    hand is in contact with an object."""
    masks, contacts = {}, []
    for k, a in enumerate(item["annotations"]):
        where = f"{path} annotations/{k}"
        masks[str(need(a, "id", where))] = polygon_mask(need(a, "segments", where, list), height, width)
        name = str(need(a, "name", where))
        contact = a.get("in_contact_object")
        if "hand" in name and contact is not None and str(contact) not in NOT_IN_CONTACT:
            contacts.append((str(a["id"]), str(contact)))
    if not contacts:
        return None
    reach = max(1, round(CONTACT_DILATION * float(np.hypot(height, width))))
    region = np.zeros((height, width), bool)
    for hand, obj in contacts:
        if obj not in masks:
            raise AnnotationFormatError(path, "in_contact_object", f"{obj!r} names no mask of the frame")
        region |= masks[obj] & dilate(masks[hand], reach)
    return region


def quaternion_rotation(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def fields_motion(root: Path, video: str, numbers: list[int], width: int) -> np.ndarray | None:
    """The camera's motion in pixels of a ``width``-wide frame between consecutive episode frames, from EPIC-Fields;
    None without a file or with a frame it has no pose for."""
    path = next((Path(root) / d / f"{video}.json" for d in ("EPIC-Fields", "epic_fields")
                 if (Path(root) / d / f"{video}.json").is_file()), None)
    if path is None:
        return None
    data = read_json(path)
    camera = need(data, "camera", path, dict)
    params, fields_width = need(camera, "params", path, list), need(camera, "width", path, (int, float))
    images = need(data, "images", path, (list, dict))
    rows = images.items() if isinstance(images, dict) else ((r[-1], r[:-1]) for r in images)
    poses = {}
    for name, values in rows:
        if len(values) != 7:
            raise AnnotationFormatError(path, f"images/{name}", "expected qw, qx, qy, qz, tx, ty, tz")
        poses[frame_number_of(str(name))] = values[:4]
    if any(n not in poses for n in numbers):
        return None
    rotations = np.stack([quaternion_rotation(poses[n]) for n in numbers])
    return motion_from_poses(rotations, float(params[0]) * width / float(fields_width))


def frame_number_of(name: str) -> int | None:
    match = re.search(r"frame_(\d{10})", name)
    return int(match.group(1)) if match else None


def episode(root: Path, clip: str, size: tuple[int, int]) -> Episode:
    from PIL import Image

    split, video, sub = clip.split("/", 2)
    path = Path(root) / SPARSE / "annotations" / split / f"{video}.json"
    items = sorted((e for e in entries(path) if e["image"]["subsequence"] == sub),
                   key=lambda e: frame_number(e["image"]["name"], path))
    archive = Path(root) / SPARSE / "rgb_frames" / split / video.split("_")[0] / f"{video}.zip"
    try:
        zipped = zipfile.ZipFile(archive)
    except (OSError, zipfile.BadZipFile) as exc:
        raise AnnotationFormatError(archive, "<zip>", f"cannot be opened ({exc})") from None
    frames, annotations, objects = [], [], []
    with zipped:
        members = {Path(n).name: n for n in zipped.namelist()}
        for t, item in enumerate(items):
            name = item["image"]["name"]
            member = members.get(name) or members.get(Path(name).with_suffix(".jpg").name)
            if member is None:
                raise AnnotationFormatError(archive, name, "frame missing from the zip")
            with Image.open(io.BytesIO(zipped.read(member))) as image:
                rgb = np.array(image.convert("RGB"))
            rescale = Rescale(rgb.shape[:2], size)
            frames.append(rescale.frames(rgb[None])[0])
            region = interaction(item, *rgb.shape[:2], path)
            if region is None or not region.any():
                annotations.append(FrameAnnotation(time=float(t), visible=False))
            else:
                annotations.append(FrameAnnotation(time=float(t), mask=rescale.mask(region)))
                contacted = {str(h.get("in_contact_object")) for h in item["annotations"]}
                objects += [a["name"] for a in item["annotations"] if str(a["id"]) in contacted]
    numbers = [frame_number(e["image"]["name"], path) for e in items]
    gap = float(np.median(np.diff(numbers))) if len(numbers) > 1 else 1.0
    target = max(set(objects), key=objects.count) if objects else "object"
    return Episode(name=safe_name(f"{video}-{sub}"), kind=HUMAN, frames=np.stack(frames),
                   instruction=f"interact with the {target}", fps=video_fps(video) / max(gap, 1.0), dataset=NAME,
                   embodiment="human", annotations=annotations, meta={"clip": clip, "frame_numbers": numbers},
                   camera_motion=fields_motion(root, video, numbers, size[1]))
