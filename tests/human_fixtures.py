"""Tiny human-video data sets in each source's published layout (../docs/data.md#human-video), written by the tests.

Every fixture is ``FRAMES`` frames of ``SOURCE_W`` x ``SOURCE_H`` pixels whose interaction region is centred on
``POINT`` (source pixels) in every annotated frame, so that its field's peak must land on :func:`expected_peak` at
the model's frame size. ``shaky=True`` gives HOI4D-style camera poses that turn 10 degrees per frame.
"""

from __future__ import annotations

import csv
import io
import json
import zipfile
from pathlib import Path

import numpy as np
from PIL import Image

SOURCE_W, SOURCE_H = 128, 96
FRAMES = 24
POINT = (80.0, 40.0)  # (x, y) in source pixels


def expected_peak(size: tuple[int, int]) -> tuple[float, float]:
    """POINT at a model frame of ``size`` = (height, width), the whole frame resized."""
    return (POINT[0] + 0.5) * size[1] / SOURCE_W - 0.5, (POINT[1] + 0.5) * size[0] / SOURCE_H - 0.5


def frame_images(n: int = FRAMES) -> list[np.ndarray]:
    """A fixed textured scene (no camera motion in the pixels)."""
    rng = np.random.default_rng(0)
    scene = (rng.integers(0, 255, (SOURCE_H // 8, SOURCE_W // 8, 3))).astype(np.uint8)
    image = np.kron(scene, np.ones((8, 8, 1), np.uint8))
    return [image.copy() for _ in range(n)]


def write_video(path: Path, frames: list[np.ndarray], fps: int) -> None:
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=fps)
        stream.width, stream.height, stream.pix_fmt = SOURCE_W, SOURCE_H, "yuv420p"
        for image in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def square(cx: float, cy: float, half: float) -> list[list[float]]:
    return [[cx - half, cy - half], [cx + half, cy - half], [cx + half, cy + half], [cx - half, cy + half]]


# ------------------------------------------------------------------------------------------------- generic

def generic(root: Path, gaps: bool = False) -> Path:
    """One clip, frames/*.png, a point at POINT; with ``gaps``: frames 10-11 unannotated (a gap of 2), 15-17 too (a
    gap of 3), frame 20 occluded."""
    clip = root / "clip_a"
    (clip / "frames").mkdir(parents=True)
    for i, image in enumerate(frame_images()):
        Image.fromarray(image).save(clip / "frames" / f"{i:05d}.png")
    skip = {10, 11, 15, 16, 17} if gaps else set()
    entries = [{"frame": i, "points": [{"x": POINT[0], "y": POINT[1]}]} for i in range(FRAMES) if i not in skip]
    if gaps:
        entries[[e["frame"] for e in entries].index(20)] = {"frame": 20, "visible": False}
    data = {"fps": 10, "instruction": "open the drawer", "frames": entries}
    (clip / "annotations.json").write_text(json.dumps(data))
    return root


# ------------------------------------------------------------------------------------------------- EPIC VISOR

def epic_visor(root: Path, not_in_contact: tuple[int, ...] = ()) -> Path:
    """P01_101 (50 fps), one subsequence, every 10th frame annotated: the object (a square around POINT's left)
    touches the right hand, which overlaps it; frames in ``not_in_contact`` are ``hand-not-in-contact``."""
    sparse = root / "GroundTruth-SparseAnnotations"
    (sparse / "annotations" / "train").mkdir(parents=True)
    (sparse / "rgb_frames" / "train" / "P01").mkdir(parents=True)
    x, y = POINT
    # object columns 70..89 (PIL fills both edges), hand 86..100: they share columns 86..89, and the hand dilated
    # by 1 px reaches 85: the region is columns 85..89 of rows 34..46 (the hand's rows 35..45 dilated), centre (87, 40)
    obj, hand = [[70, y - 10], [89, y - 10], [89, y + 10], [70, y + 10]], [[86, y - 5], [100, y - 5], [100, y + 5],
                                                                              [86, y + 5]]
    entries = []
    with zipfile.ZipFile(sparse / "rgb_frames" / "train" / "P01" / "P01_101.zip", "w") as archive:
        for i, image in enumerate(frame_images()):
            name = f"P01_101_frame_{10 * i + 1:010d}.jpg"
            buffer = io.BytesIO()
            Image.fromarray(image).save(buffer, format="JPEG")
            archive.writestr(name, buffer.getvalue())
            contact = "hand-not-in-contact" if i in not_in_contact else "obj1"
            entries.append({"image": {"image_path": f"P01_101/{name}", "name": name, "subsequence": "P01_101_seq_00001",
                                      "video": "P01_101"},
                            "annotations": [
                                {"id": "obj1", "name": "drawer", "class_id": 7, "exhaustive": 1, "segments": [obj]},
                                {"id": "hand1", "name": "right hand", "class_id": 301, "exhaustive": 1,
                                 "in_contact_object": contact, "on_which_hand": None, "segments": [hand]}]})
    (sparse / "annotations" / "train" / "P01_101.json").write_text(json.dumps({"video_annotations": entries}))
    return root


def epic_fields(root: Path, degrees_per_frame: float, as_dict: bool = False) -> None:
    """EPIC-Fields poses of P01_101's annotated frames, turning about the vertical axis."""
    rows = []
    for i in range(FRAMES):
        a = np.radians(degrees_per_frame * i) / 2
        rows.append([float(np.cos(a)), 0.0, float(np.sin(a)), 0.0, 0.1, 0.0, 0.0, f"frame_{10 * i + 1:010d}.jpg"])
    images = {r[-1]: r[:-1] for r in rows} if as_dict else rows
    (root / "EPIC-Fields").mkdir(parents=True, exist_ok=True)
    (root / "EPIC-Fields" / "P01_101.json").write_text(json.dumps(
        {"camera": {"id": 1, "model": "OPENCV", "width": 456, "height": 256,
                    "params": [228, 228, 228, 128, 0, 0, 0, 0]},
         "images": images, "points": []}))


VISOR_POINT = (87.0, 40.0)  # the centre of the object's part that the hand touches (see epic_visor)


# ------------------------------------------------------------------------------------------------- HOI4D

HOI4D_SEQUENCE = "ZY20210800001/H1/C1/N19/S100/s01/T1"


def hoi4d(root: Path, shaky: bool = False) -> Path:
    """One sequence: a red 3 x 3 object (label 1) centred on POINT, held inside a 2 px thick ring of the green right
    hand (label 2), so the whole object lies within the hand's dilation; camera poses still, or turning 10 degrees
    a frame with ``shaky``."""
    seq = root / HOI4D_SEQUENCE
    write_video(seq / "align_rgb" / "image.mp4", frame_images(), 15)
    (seq / "2Dseg" / "mask").mkdir(parents=True)
    x, y = int(POINT[0]), int(POINT[1])
    for t in range(FRAMES):
        labels = np.zeros((SOURCE_H, SOURCE_W, 3), np.uint8)
        labels[y - 3:y + 4, x - 3:x + 4] = (0, 128, 0)  # the hand around ...
        labels[y - 1:y + 2, x - 1:x + 2] = (128, 0, 0)  # ... the object, centred on POINT
        labels[10:20, 10:20] = (128, 128, 0)  # another object, far from the hand: not the interaction
        Image.fromarray(labels).save(seq / "2Dseg" / "mask" / f"{t:05d}.png")
    lines = []
    for t in range(FRAMES):
        a = np.radians(10.0 * t) if shaky else 0.0
        pose = np.array([[np.cos(a), -np.sin(a), 0, 0], [np.sin(a), np.cos(a), 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
        lines += [f"{t} {t} {t + 1}", *(" ".join(f"{v:.6f}" for v in row) for row in pose)]
    (seq / "3Dseg").mkdir(parents=True)
    (seq / "3Dseg" / "output.log").write_text("\n".join(lines) + "\n")
    (seq / "action").mkdir(parents=True)
    (seq / "action" / "color.json").write_text(json.dumps({"events": [
        {"event": "Grasp", "startTime": 0.8, "endTime": 1.6}, {"event": "Reach", "startTime": 0.0, "endTime": 0.8}]}))
    return root


# ------------------------------------------------------------------------------------------------- H2O

H2O_TAKE = "subject1/h1/0"
FX = FY = 100.0


def h2o(root: Path) -> Path:
    """cam4 of one take: the right hand flagged, its five fingertips at a 3-D point that projects onto POINT."""
    cam = root / H2O_TAKE / "cam4"
    for name in ("rgb", "cam_pose", "hand_pose", "hand_pose_MANO", "obj_pose"):
        (cam / name).mkdir(parents=True)
    cx, cy = SOURCE_W / 2, SOURCE_H / 2
    (cam / "cam_intrinsics.txt").write_text(f"{FX} {FY} {cx} {cy} {SOURCE_W} {SOURCE_H}\n")
    z = 0.5
    tip = [(POINT[0] - cx) * z / FX, (POINT[1] - cy) * z / FY, z]
    for t, image in enumerate(frame_images()):
        Image.fromarray(image).save(cam / "rgb" / f"{t:06d}.png")
        (cam / "cam_pose" / f"{t:06d}.txt").write_text(" ".join(map(str, np.eye(4).reshape(-1))))
        joints = np.tile([0.1, 0.1, z], (21, 1))
        joints[[4, 8, 12, 16, 20]] = tip
        left = np.concatenate([[0.0], np.zeros(63)])
        right = np.concatenate([[1.0], joints.reshape(-1)])
        (cam / "hand_pose" / f"{t:06d}.txt").write_text(" ".join(map(str, np.concatenate([left, right]))))
    return root


# ------------------------------------------------------------------------------------------------- MECCANO

def meccano(root: Path, header: bool = False) -> Path:
    """Video 0001, one action over frames 1..24: two active-object boxes, the one centred on POINT next to a hand."""
    (root / "frames" / "0001").mkdir(parents=True)
    for i, image in enumerate(frame_images()):
        Image.fromarray(image).save(root / "frames" / "0001" / f"{i + 1:05d}.jpg")
    with (root / "MECCANO_train_actions.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        if header:
            writer.writerow(["video_id", "action_id", "action_name", "start_frame", "end_frame"])
        writer.writerow(["0001", "3", "take_screwdriver", "00001.jpg", f"{FRAMES:05d}.jpg"])
    images, annotations = [], []
    for i in range(FRAMES):
        images.append({"id": i + 1, "file_name": f"0001_{i + 1:05d}.jpg", "width": SOURCE_W, "height": SOURCE_H})
        annotations.append({"id": 2 * i + 1, "image_id": i + 1, "category_id": 4, "bbox": [10, 10, 12, 12]})
        annotations.append({"id": 2 * i + 2, "image_id": i + 1, "category_id": 9,
                            "bbox": [POINT[0] - 6, POINT[1] - 4, 12, 8]})
    (root / "instances_meccano_train.json").write_text(json.dumps(
        {"images": images, "annotations": annotations, "categories": [{"id": 4}, {"id": 9}]}))
    with (root / "hands_train.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["filename", "region_count", "region_shape_attributes", "region_attributes"])
        for i in range(FRAMES):
            rect = {"name": "rect", "x": POINT[0] + 8, "y": POINT[1] - 5, "width": 10, "height": 10}
            writer.writerow([f"0001_{i + 1:05d}.jpg", 1, json.dumps(rect), json.dumps({"class": "DX_Hand"})])
    return root


# ------------------------------------------------------------------------------------------------- Ego4D FHO

def ego4d_fho(root: Path, imu: bool = True) -> Path:
    """A 60-frame canonical video; one state change: pre 20, pnr 26, post 32, the object box centred on POINT;
    the right hand at POINT at the contact frame; an IMU file at rest."""
    uid = "0a1b2c3d-video"
    write_video(root / "v2" / "full_scale" / f"{uid}.mp4", frame_images(60), 30)
    box = {"object_type": "object_of_change", "structured_noun": "drawer", "instance_number": 1,
           "bbox": {"x": POINT[0] - 8, "y": POINT[1] - 6, "width": 16, "height": 12}}
    hand = {"object_type": "right_hand", "bbox": {"x": 0, "y": 0, "width": 5, "height": 5}}

    def moment(n: int) -> dict:
        return {"frame_number": n, "clip_frame_number": n, "width": SOURCE_W, "height": SOURCE_H, "bbox": [box, hand]}

    clip = {"video_uid": uid, "clip_id": 7, "clip_uid": "clip-7", "clip_parent_start_sec": 0.0,
            "pre_frame": moment(20), "pnr_frame": moment(26), "post_frame": moment(32)}
    (root / "v2" / "annotations").mkdir(parents=True)
    (root / "v2" / "annotations" / "fho_scod_train.json").write_text(json.dumps({"clips": [clip]}))
    hands = {"version": "1", "date": "", "description": "", "manifest": "", "split": "train", "clips": [
        {"clip_id": 7, "clip_uid": "clip-7", "video_uid": uid, "frames": [
            {"action_start_frame": 18, "pnr_frame": {"frame": 26, "clip_frame": 26},
             "contact_frame": {"frame": 24, "clip_frame": 24, "boxes": [{"right_hand": list(POINT)}]},
             "pre_45": {"frame": 10, "clip_frame": 10}}]}]}
    (root / "v2" / "annotations" / "fho_hands_train.json").write_text(json.dumps(hands))
    if imu:
        (root / "v2" / "imu").mkdir(parents=True)
        with (root / "v2" / "imu" / f"{uid}.csv").open("w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["component_idx", "component_timestamp_ms", "canonical_timestamp_ms", "gyro_x", "gyro_y",
                             "gyro_z", "accl_x", "accl_y", "accl_z"])
            for k in range(0, 2100, 5):
                writer.writerow([0, k, k, 0.0, 0.001, 0.0, 0.0, 9.8, 0.0])
    return root


WRITERS = {"generic": generic, "epic_visor": epic_visor, "hoi4d": hoi4d, "h2o": h2o, "meccano": meccano,
           "ego4d_fho": ego4d_fho}
POINTS = {"epic_visor": VISOR_POINT}  # where a source's region is not centred on POINT itself
