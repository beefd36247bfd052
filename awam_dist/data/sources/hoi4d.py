"""HOI4D: one episode per sequence.

    ROOT/ZY2021080000{cam}/H*/C*/N*/S*/s*/T*/align_rgb/image.mp4      15 fps
    .../2Dseg/mask/00000.png            (or 2Dseg/shift_mask/) RGB label masks, PASCAL-VOC palette
    .../3Dseg/output.log                per frame: a line of 3 integers, then the 4 x 4 camera-to-world pose
    .../action/color.json               {"events": [{"event", "startTime", "endTime"}]}
                                        (or {"markResult": {"marks": [{"event", "hdTimeStart", "hdTimeEnd"}]}})
    ROOT/camera_params/ZY2021080000{cam}/intrin.npy    3 x 3 intrinsics, when present

**Interaction region**: the object pixels (every label but the background, index 0, and the right hand, index 2 =
(0, 128, 0) in every category) inside the right-hand mask dilated by ``CONTACT_DILATION`` of the frame diagonal: the
part of the object the hand holds. A frame without hand or without object pixels near it is occluded (an empty
field); a frame without a mask file is unannotated. **Camera motion**: from ``3Dseg/output.log`` (rotation times
the focal length of ``intrin.npy``, or of the default field of view when that file is absent). The instruction
joins the sequence's action events in time order ("reach, then grasp, then pick up").
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from awam_dist.data.clips import Episode
from awam_dist.data.sampler import HUMAN
from awam_dist.data.sources.human import (
    AnnotationFormatError,
    Rescale,
    dilate,
    focal_px,
    motion_from_poses,
    read_json,
    video_frames,
)
from awam_dist.data.sources.lerobot import safe_name
from awam_dist.data.targets import FrameAnnotation

NAME = "hoi4d"
FPS = 15.0
RIGHT_HAND = (0, 128, 0)  # palette index 2
CONTACT_DILATION = 0.01


def clips(root: Path) -> list[str]:
    found = sorted(p.parent.parent.relative_to(root).as_posix()
                   for p in Path(root).glob("ZY2021080000*/H*/C*/N*/S*/s*/T*/align_rgb/image.mp4"))
    if not found:
        raise AnnotationFormatError(root, "ZY2021080000*/H*/C*/N*/S*/s*/T*/align_rgb/image.mp4", "no sequence found")
    return found


def poses(path: Path) -> np.ndarray:
    """Open3D/Redwood trajectory .log: per frame a header line of 3 integers, then 4 rows of 4 numbers."""
    try:
        rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
    except OSError as exc:
        raise AnnotationFormatError(path, "<file>", f"cannot be read ({exc})") from None
    if len(rows) % 5:
        raise AnnotationFormatError(path, "<trajectory>", f"{len(rows)} lines, not a multiple of 5")
    out = []
    for k in range(0, len(rows), 5):
        if len(rows[k]) != 3 or any(len(r) != 4 for r in rows[k + 1:k + 5]):
            raise AnnotationFormatError(path, f"<pose {k // 5}>", "expected a line of 3 integers and 4 rows of 4")
        out.append(np.array(rows[k + 1:k + 5], dtype=np.float64))
    return np.stack(out)


def events(path: Path) -> list[str]:
    data = read_json(path)
    if "events" in data:
        items, start = data["events"], "startTime"
    elif isinstance(data.get("markResult"), dict) and "marks" in data["markResult"]:
        items, start = data["markResult"]["marks"], "hdTimeStart"
    else:
        raise AnnotationFormatError(path, "events | markResult/marks", "missing")
    named = []
    for i, item in enumerate(items):
        if not isinstance(item, dict) or "event" not in item or start not in item:
            raise AnnotationFormatError(path, f"events/{i}", f"needs 'event' and {start!r}")
        named.append((float(item[start]), str(item["event"])))
    return [name for _, name in sorted(named)]


def masks_folder(sequence: Path) -> Path:
    for name in ("mask", "shift_mask"):
        if (sequence / "2Dseg" / name).is_dir():
            return sequence / "2Dseg" / name
    raise AnnotationFormatError(sequence / "2Dseg", "mask | shift_mask", "folder missing")


def interaction(mask_path: Path, reach_fraction: float = CONTACT_DILATION) -> np.ndarray:
    from PIL import Image

    try:
        with Image.open(mask_path) as image:
            labels = np.asarray(image.convert("RGB"))
    except OSError as exc:
        raise AnnotationFormatError(mask_path, "<mask>", f"cannot be read ({exc})") from None
    hand = (labels == RIGHT_HAND).all(axis=2)
    objects = labels.any(axis=2) & ~hand
    reach = max(1, round(reach_fraction * float(np.hypot(*hand.shape))))
    return objects & dilate(hand, reach)


def episode(root: Path, clip: str, size: tuple[int, int]) -> Episode:
    sequence = Path(root) / clip
    frames, source, _ = video_frames(sequence / "align_rgb" / "image.mp4", size)
    rescale = Rescale(source, size)
    masks = masks_folder(sequence)
    annotations = []
    for path in sorted(masks.glob("*.png")):
        t = int(path.stem)
        if t >= len(frames):
            continue
        region = interaction(path)
        annotations.append(FrameAnnotation(time=float(t), mask=rescale.mask(region)) if region.any()
                           else FrameAnnotation(time=float(t), visible=False))
    motion = None
    log = sequence / "3Dseg" / "output.log"
    if log.is_file():
        c2w = poses(log)
        if len(c2w) < len(frames):
            raise AnnotationFormatError(log, "<trajectory>", f"{len(c2w)} poses for {len(frames)} frames")
        camera = Path(clip).parts[0]
        intrin = Path(root) / "camera_params" / camera / "intrin.npy"
        focal = float(np.load(intrin, allow_pickle=False)[0, 0]) if intrin.is_file() else focal_px(source[1])
        motion = motion_from_poses(c2w[:len(frames)], focal * rescale.sx)
    action = sequence / "action" / "color.json"
    steps = events(action) if action.is_file() else []
    instruction = ", then ".join(dict.fromkeys(s.lower() for s in steps)) or "manipulate the object"
    return Episode(name=safe_name(clip.replace("/", "-")), kind=HUMAN, frames=frames, instruction=instruction,
                   fps=FPS, dataset=NAME, embodiment="human", annotations=annotations, meta={"clip": clip},
                   camera_motion=motion)
