"""The human-video importers (awam_dist/data/sources/: epic_visor, ego4d_fho, hoi4d, h2o, meccano, generic) on
fixtures written in each source's published layout (tests/human_fixtures.py): the field's peak lands on the known
interaction point, occluded and not-in-contact frames give empty fields, short gaps are filled and long ones not,
a shaky camera (from its poses) is rejected, malformed files name the file and the key, ``awam-build-human``
builds every source, and a Stage I toy run trains on all six."""

from __future__ import annotations

import importlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from awam_dist.config import load_config
from awam_dist.data.clips import ClipMaker, spread_currents
from awam_dist.data.encoders import FrozenEncoders
from awam_dist.data.sources.human import AnnotationFormatError, motion_from_gyro, motion_from_poses, rotation_angles
from awam_dist.data.targets import build_fields, peak_positions
from tests import human_fixtures as fx
from tests.launch import STAGE1_TOY, launch, metrics

SOURCES = tuple(fx.WRITERS)
CFG = load_config(STAGE1_TOY)
SIZE = (CFG.model.image_height, CFG.model.image_width)


def read(source: str, root: Path):
    reader = importlib.import_module(f"awam_dist.data.sources.{source}")
    clips = reader.clips(root)
    return reader.episode(root, clips[0], SIZE)


def fields_of(episode):
    return build_fields(episode.annotations, list(range(len(episode.frames))), *SIZE, CFG.data.targets)


@pytest.mark.parametrize("source", SOURCES)
def test_the_fields_peak_on_the_known_interaction_point(source, tmp_path):
    episode = read(source, fx.WRITERS[source](tmp_path))
    assert episode.frames.shape[1:] == (*SIZE, 3) and episode.frames.dtype == np.uint8 and episode.kind == "human"
    result = fields_of(episode)
    annotated = np.flatnonzero(result.annotated & ~result.occluded)
    assert len(annotated) >= 3, source
    point = fx.POINTS.get(source, fx.POINT)
    expected = ((point[0] + 0.5) * SIZE[1] / fx.SOURCE_W - 0.5, (point[1] + 0.5) * SIZE[0] / fx.SOURCE_H - 0.5)
    peaks = peak_positions(result.fields[annotated])
    distance = np.hypot(peaks[:, 0] - expected[0], peaks[:, 1] - expected[1])
    assert distance.max() <= 2.0, (source, peaks[:3], expected)
    assert episode.instruction and " " in episode.instruction


def test_hands_not_in_contact_give_empty_fields(tmp_path):
    episode = read("epic_visor", fx.epic_visor(tmp_path, not_in_contact=(3, 4)))
    result = fields_of(episode)
    assert result.occluded[[3, 4]].all() and not result.fields[[3, 4]].any() and not result.valid[[3, 4]].any()
    assert result.valid[[0, 1, 2, 5]].all()
    assert episode.instruction == "interact with the drawer" and episode.fps == pytest.approx(5.0)  # 50 fps / 10


def test_a_gap_of_two_frames_is_filled_a_longer_one_and_an_occluded_frame_are_not(tmp_path):
    result = fields_of(read("generic", fx.generic(tmp_path, gaps=True)))
    assert result.interpolated[[10, 11]].all() and result.valid[[10, 11]].all()
    assert not result.valid[[15, 16, 17]].any() and not result.fields[[15, 16, 17]].any()
    assert result.occluded[20] and not result.fields[20].any()


def test_a_shaky_camera_is_rejected_from_its_poses(tmp_path):
    encoders = FrozenEncoders.tiny(CFG.model, 0)
    kept = {}
    for shaky in (False, True):
        root = fx.hoi4d(tmp_path / str(shaky), shaky=shaky)
        episode = read("hoi4d", root)
        assert episode.camera_motion is not None and len(episode.camera_motion) == len(episode.frames) - 1
        maker = ClipMaker(CFG.model, encoders, CFG.data.targets)
        kept[shaky] = maker.samples(episode, spread_currents(len(episode.frames), CFG.model, 2))
        assert maker.shake_from == {"camera": 2, "frames": 0}
        counts = maker.counts.as_dict()
        assert counts.get("rejected/camera_shake", 0) == (2 if shaky else 0), counts
    # the frames themselves never move: only the poses tell the shaky clip apart
    assert len(kept[False]) == 2 and kept[True] == []
    assert "reach, then grasp" == read("hoi4d", tmp_path / "False").instruction


@pytest.mark.parametrize("as_dict", [False, True])
def test_epic_fields_poses_give_visor_its_camera_motion(tmp_path, as_dict):
    root = fx.epic_visor(tmp_path)
    assert read("epic_visor", root).camera_motion is None  # no EPIC-Fields file: from the frames
    fx.epic_fields(root, 10.0, as_dict=as_dict)
    motion = read("epic_visor", root).camera_motion
    # 10 degrees a frame, fx 228 of 456 px, frames 64 px wide: 32 px x 0.1745 rad
    assert motion == pytest.approx(np.full(fx.FRAMES - 1, 32.0 * np.radians(10.0)), rel=1e-6)


def test_camera_motion_from_poses_and_gyro_is_focal_times_angle():
    angles = np.radians([0.0, 2.0, 5.0])
    poses = np.stack([np.array([[np.cos(a), 0, np.sin(a), 0], [0, 1, 0, 0], [-np.sin(a), 0, np.cos(a), 0],
                                [0, 0, 0, 1]]) for a in angles])
    assert rotation_angles(poses) == pytest.approx(np.radians([2.0, 3.0]))
    assert motion_from_poses(poses, 100.0) == pytest.approx(100.0 * np.radians([2.0, 3.0]))
    times = np.linspace(0.0, 1.0, 201)
    gyro = np.tile([0.0, 0.5, 0.0], (201, 1))  # 0.5 rad/s
    assert motion_from_gyro(times, gyro, np.array([0.0, 0.1, 0.3]), 10.0) == pytest.approx([0.5, 1.0])


def _edit_json(path: Path, change) -> Path:
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))
    return path


def _break(source: str, root: Path) -> tuple[Path, str]:
    """Damage one key of the fixture: (the file, the key the error must name)."""
    if source == "generic":
        path = _edit_json(root / "clip_a" / "annotations.json", lambda d: d["frames"][2]["points"][0].pop("y"))
        return path, "frames/2/points/0"
    if source == "epic_visor":
        path = _edit_json(next(root.rglob("P01_101.json")),
                          lambda d: d["video_annotations"][1]["annotations"][0].pop("segments"))
        return path, "segments"
    if source == "hoi4d":
        path = next(root.rglob("color.json"))
        path.write_text(json.dumps({"marks": []}))
        return path, "markResult"
    if source == "h2o":
        path = next(root.rglob("hand_pose/000003.txt"))
        path.write_text("1 2 3")
        return path, "21 x 3"
    if source == "meccano":
        path = _edit_json(root / "instances_meccano_train.json", lambda d: d["images"][0].update(file_name="frame.jpg"))
        return path, "images/0/file_name"
    path = _edit_json(next(root.rglob("fho_scod_train.json")), lambda d: d["clips"][0]["pnr_frame"].pop("frame_number"))
    return path, "frame_number"


@pytest.mark.parametrize("source", SOURCES)
def test_a_malformed_file_names_the_file_and_the_key(source, tmp_path):
    root = fx.WRITERS[source](tmp_path)
    path, key = _break(source, root)
    with pytest.raises(AnnotationFormatError) as error:
        read(source, root)
    assert str(path) in str(error.value) and key in str(error.value), str(error.value)


def test_meccano_reads_action_files_with_and_without_a_header_and_hands_by_any_name(tmp_path):
    assert read("meccano", fx.meccano(tmp_path / "a", header=True)).instruction == "take screwdriver"
    root = fx.meccano(tmp_path / "b")
    (root / "hands_train.csv").rename(root / "MECCANO_Hands_boxes_train.csv")
    episode = read("meccano", root)
    assert episode.instruction == "take screwdriver"
    # of the frame's two active-object boxes, the one beside the hand (centred on POINT), not the first
    chosen = episode.annotations[0].points[0]
    assert np.hypot(*(chosen - fx.expected_peak(SIZE))) < 0.5
    (root / "MECCANO_Hands_boxes_train.csv").unlink()
    far = read("meccano", root).annotations[0].points[0]  # without hands: the first box by annotation id
    assert np.hypot(*(far - fx.expected_peak(SIZE))) > 10


def build(source: str, root: Path, out: Path, *extra: str) -> dict:
    from tools.build_human import main

    return main(["--source", source, "--toy", "--root", str(root), "--out", str(out), "--clips-per-episode", "2",
                 *extra])


@pytest.mark.slow
def test_every_source_builds_and_one_stage1_toy_run_trains_on_all_six(toy_data, tmp_path):
    sources = []
    for source in SOURCES:
        out = tmp_path / "shards" / source
        report = build(source, fx.WRITERS[source](tmp_path / "raw" / source), out)
        assert report["samples"]["human"] >= 1 and report["samples"]["robot"] == 0, (source, report)
        assert sum(report["shake_from"].values()) == report["filters"]["clips"]
        shards = sorted((out / "human").glob(f"{source}-*.tar"))
        assert shards, source
        sources.append({"name": source, "kind": "human", "shards": [str(out / "human" / "*.tar")]})
        assert build(source, tmp_path / "raw" / source, out) == report  # a rerun skips every finished unit
    assert json.loads((tmp_path / "shards" / "h2o" / "report.json").read_text())["shake_from"]["camera"] > 0
    layer = tmp_path / "human_sources.yaml"
    robot = {"name": "metaworld_robot", "kind": "robot", "shards": [str(toy_data / "robot" / "*.tar")]}
    layer.write_text(json.dumps({"data": {"sources": [robot, *sources]}}))
    run = tmp_path / "run"
    launch(2, run, "data.source=shards", "train.steps=3", "checkpoint.every=3", "log.val_every=0",
           "log.preview_every=0", "data.holdout=0", "schedule.calibration_steps=1", "schedule.world_warmup_steps=1",
           config=(STAGE1_TOY, layer))
    rows = metrics(run)
    assert [r["step"] for r in rows] == [1, 2, 3] and all(np.isfinite(r["loss"]) for r in rows)
    assert any("human" in r["kind"] for r in rows)
    shutil.rmtree(tmp_path / "raw")


def test_a_check_lists_the_clips_and_builds_nothing_and_a_bad_root_is_one_line(tmp_path, monkeypatch, capsys):
    from tools import cli

    root = fx.WRITERS["generic"](tmp_path / "raw")
    out = tmp_path / "never"
    plan = build("generic", root, out, "--check")["plan"]
    clips = importlib.import_module("awam_dist.data.sources.generic").clips(root)
    assert plan[0].startswith(f"generic at {root}: {len(clips)} clips, 2 windows each") and not out.exists()
    empty = tmp_path / "empty"
    empty.mkdir()
    monkeypatch.setattr("sys.argv", ["awam-build-human", "--source", "generic", "--toy", "--root", str(empty),
                                     "--out", str(out), "--check"])
    assert cli.build_human() == 2  # a user error: one line, no traceback
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line == f"error: {empty}: <clip>/annotations.json: no clip directory found"
