"""H2O (two hands and objects): one episode per take, seen by one camera (default ``cam4``, the head-mounted one).

    ROOT/subjectN/<scene>/<take>/cam{0..4}/rgb/000000.png           frames
    .../cam4/cam_pose/000000.txt      16 numbers: the 4 x 4 camera-to-world matrix
    .../cam4/hand_pose/000000.txt     128 numbers: left flag, 21 x 3 xyz, right flag, 21 x 3 xyz (camera coordinates)
    .../cam4/cam_intrinsics.txt       fx fy cx cy width height

Folder names differ in case between the data set's README and its player (``hand_pose_mano``), so they are found
case-insensitively. **Interaction region**: the fingertips of each flagged hand (flag 1), projected through the
intrinsics; a frame without a flagged hand, or whose fingertips all lie behind the camera, is occluded (an empty
field). The fingertips are joints 4, 8, 12, 16 and 20 of the 21 (the MANO/OpenPose order the data set's player
draws; the reference marks the order unconfirmed, so a wrong order would move the points to other joints of the
same hand). Units of xyz do not matter for the projection. **Camera motion**: from ``cam_pose`` (the rotation
between frames times fx). fps: 30 (the capture rate of the data set's paper; unconfirmed in the files). The
instruction is the scene's: H2O's action labels are ids without names in the files.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from awam_dist.data.clips import Episode
from awam_dist.data.sampler import HUMAN
from awam_dist.data.sources.human import AnnotationFormatError, Rescale, image_frames, motion_from_poses, numbers
from awam_dist.data.sources.lerobot import safe_name
from awam_dist.data.targets import FrameAnnotation

NAME = "h2o"
CAMERA = "cam4"
FPS = 30.0
FINGERTIPS = (4, 8, 12, 16, 20)


def folder(parent: Path, name: str) -> Path:
    """The child of ``parent`` named ``name`` in any case."""
    for child in parent.iterdir():
        if child.name.lower() == name.lower():
            return child
    raise AnnotationFormatError(parent, name, "folder missing")


def clips(root: Path, camera: str = CAMERA) -> list[str]:
    found = sorted(p.parent.parent.relative_to(root).as_posix() for p in Path(root).glob(f"subject*/*/*/{camera}/rgb"))
    if not found:
        raise AnnotationFormatError(root, f"subject*/<scene>/<take>/{camera}/rgb", "no take found")
    return found


def intrinsics(path: Path) -> tuple[float, float, float, float]:
    fx, fy, cx, cy, _, _ = numbers(path, 6, "fx fy cx cy width height")
    return fx, fy, cx, cy


def fingertips(path: Path, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """[K, 2] source pixels of the flagged hands' fingertips in front of the camera."""
    values = numbers(path, 128, "left flag, 21 x 3, right flag, 21 x 3")
    points = []
    for start in (0, 64):
        if values[start] < 0.5:
            continue
        joints = values[start + 1:start + 64].reshape(21, 3)[list(FINGERTIPS)]
        ahead = joints[:, 2] > 0
        points.append(np.stack([fx * joints[ahead, 0] / joints[ahead, 2] + cx,
                                fy * joints[ahead, 1] / joints[ahead, 2] + cy], axis=1))
    return np.concatenate(points) if points else np.zeros((0, 2))


def episode(root: Path, clip: str, size: tuple[int, int], camera: str = CAMERA) -> Episode:
    cam = Path(root) / clip / camera
    images = sorted(folder(cam, "rgb").glob("*.png")) or sorted(folder(cam, "rgb").glob("*.jpg"))
    frames, source = image_frames(images, size)
    rescale = Rescale(source, size)
    fx, fy, cx, cy = intrinsics(cam / "cam_intrinsics.txt")
    hands, poses = folder(cam, "hand_pose"), folder(cam, "cam_pose")
    annotations, matrices = [], []
    for t, image in enumerate(images):
        tips = fingertips(hands / f"{image.stem}.txt", fx, fy, cx, cy)
        annotations.append(FrameAnnotation(time=float(t), points=rescale.points(tips)) if len(tips)
                           else FrameAnnotation(time=float(t), visible=False))
        matrices.append(numbers(poses / f"{image.stem}.txt", 16, "4 x 4 camera-to-world").reshape(4, 4))
    scene = clip.split("/")[1]
    return Episode(name=safe_name(clip.replace("/", "-")), kind=HUMAN, frames=frames,
                   instruction=f"manipulate the objects of scene {scene} with both hands", fps=FPS, dataset=NAME,
                   embodiment="human", annotations=annotations, meta={"clip": clip, "camera": camera},
                   camera_motion=motion_from_poses(np.stack(matrices), fx * rescale.sx))
