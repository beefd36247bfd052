"""LeRobot-format reader (awam_dist.data.sources.lerobot) and its shard builder (tools/build_lerobot.py).

The tests write tiny LeRobot data sets themselves: v2.1 (one parquet and one mp4 per episode and
camera, 96 x 80 frames at 20 fps, so resizing and fps resampling are exercised) and v3.0 (two
episodes per data/video file, located through meta/episodes parquet). Frames show a bright
square moving over a static textured background; states (6 dims) and actions (7 dims) are ramps.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from awam_dist.data.build import BuildRefused, SettingsChanged
from awam_dist.data.schema import clip_frames
from awam_dist.data.shards import SampleStream
from awam_dist.data.stats import MIN_STD, load_stats
from awam_dist.data.sources.lerobot import LeRobotDataset, LeRobotFormatError, episodes, resize_frames
from tests.conftest import TOY, toy_config
from tools.build_lerobot import main as build_main

CFG = toy_config()
M = CFG.model
H, W = 80, 96  # native frame size of the written videos
TASKS = ["pick the red cube", "open the drawer"]
TOP, WRIST = "observation.images.top", "observation.images.wrist"
TOLERANCE = 6.0  # mean |decoded - written| per channel value; yuv420p halves the chroma of the 8 px checkers


def pick_codec() -> str:
    for codec in ("libx264", "mpeg4"):
        try:
            av.codec.Codec(codec, "w")
            return codec
        except Exception:  # not built into this FFmpeg
            continue
    pytest.skip("no usable video encoder (libx264 or mpeg4) in PyAV")


CODEC = pick_codec()


def make_frames(n: int, seed: int, camera: str = TOP) -> np.ndarray:
    """A static textured background with a 12 x 12 bright square moving 2 px right and 1 px down per frame."""
    y, x = np.mgrid[0:H, 0:W]
    background = np.stack([(x * 2 + seed * 30) % 200 + 20, (y * 3) % 180 + 30, ((x // 8 + y // 8) % 2) * 60 + 60],
                          axis=-1).astype(np.uint8)
    if camera == WRIST:
        background = 255 - background
    frames = np.repeat(background[None], n, axis=0)
    for i in range(n):
        x0, y0 = 2 + 2 * i, 2 + i
        frames[i, y0:y0 + 12, x0:x0 + 12] = 250
    return frames


# What the current lerobot release writes by default (its video encoder's defaults): AV1 from SVT-AV1, yuv420p, a
# keyframe every 2 frames, crf 30; info.json names the codec "av1".
LEROBOT_AV1 = {"codec": "libsvtav1", "options": {"g": "2", "crf": "30"}}


def write_video(path: Path, frames: np.ndarray, fps: int, codec: str | None = None, options: dict | None = None
                ) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    codec = codec or CODEC
    if options is None:
        options = {"crf": "8"} if codec == "libx264" else {}
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=fps, options=options)
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
        if codec == "mpeg4":
            stream.bit_rate = 8_000_000
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def ramps(episode: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(n, dtype=np.float32)[:, None]
    state = (t * 0.1 + np.arange(6, dtype=np.float32) + episode).astype(np.float32)
    action = (episode * 10 + t * 0.01 * np.arange(1, 8, dtype=np.float32) - np.arange(7, dtype=np.float32))
    return state, action.astype(np.float32)


def video_feature(fps: int) -> dict:
    return {"dtype": "video", "shape": [H, W, 3], "names": ["height", "width", "channels"],
            "info": {"video.fps": fps, "video.codec": CODEC, "video.pix_fmt": "yuv420p"}}


def base_features(fps: int) -> dict:
    return {TOP: video_feature(fps), WRIST: video_feature(fps),
            "observation.state": {"dtype": "float32", "shape": [6], "names": [f"s{i}" for i in range(6)]},
            "action": {"dtype": "float32", "shape": [7], "names": [f"a{i}" for i in range(7)]},
            **{k: {"dtype": d, "shape": [1], "names": None} for k, d in (
                ("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                ("index", "int64"), ("task_index", "int64"))}}


def frame_table(episode: int, n: int, fps: int, offset: int, task: int, list_type) -> pa.Table:
    state, action = ramps(episode, n)
    return pa.table({
        "observation.state": pa.array(list(state), type=list_type(6)),
        "action": pa.array(list(action), type=list_type(7)),
        "timestamp": pa.array(np.arange(n, dtype=np.float32) / fps, type=pa.float32()),
        "frame_index": pa.array(np.arange(n), type=pa.int64()),
        "episode_index": pa.array(np.full(n, episode), type=pa.int64()),
        "index": pa.array(offset + np.arange(n), type=pa.int64()),
        "task_index": pa.array(np.full(n, task), type=pa.int64()),
    })


V21_LENGTHS, V21_FPS, V21_TASKS = (40, 34, 22), 20, (0, 1, 0)


def write_v21(root: Path) -> None:
    info = {"codebase_version": "v2.1", "robot_type": "toy_arm", "total_episodes": len(V21_LENGTHS),
            "total_frames": sum(V21_LENGTHS), "total_tasks": 2, "total_videos": 2 * len(V21_LENGTHS),
            "total_chunks": 1, "chunks_size": 1000, "fps": V21_FPS, "splits": {"train": f"0:{len(V21_LENGTHS)}"},
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
            "features": base_features(V21_FPS)}
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    (root / "meta" / "tasks.jsonl").write_text("".join(json.dumps({"task_index": i, "task": t}) + "\n"
                                                       for i, t in enumerate(TASKS)))
    (root / "meta" / "episodes.jsonl").write_text("".join(
        json.dumps({"episode_index": e, "tasks": [TASKS[V21_TASKS[e]]], "length": n}) + "\n"
        for e, n in enumerate(V21_LENGTHS)))
    offset = 0
    for e, n in enumerate(V21_LENGTHS):
        path = root / f"data/chunk-000/episode_{e:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        # fixed-size lists here (HF datasets' Sequence(length=d)); v3.0 below uses variable lists
        pq.write_table(frame_table(e, n, V21_FPS, offset, V21_TASKS[e], lambda d: pa.list_(pa.float32(), d)), path)
        for camera in (TOP, WRIST):
            write_video(root / f"videos/chunk-000/{camera}/episode_{e:06d}.mp4", make_frames(n, e, camera), V21_FPS)
        offset += n


V3_LENGTHS, V3_FPS, V3_FILES, V3_TASKS = (30, 26, 24), 10, (0, 0, 1), (1, 0, 1)


def write_v30(root: Path, codec: str | None = None, options: dict | None = None) -> None:
    features = base_features(V3_FPS)
    if codec == LEROBOT_AV1["codec"]:
        for camera in (TOP, WRIST):
            features[camera]["info"]["video.codec"] = "av1"
    info = {"codebase_version": "v3.0", "robot_type": "toy_arm", "total_episodes": len(V3_LENGTHS),
            "total_frames": sum(V3_LENGTHS), "total_tasks": 2, "chunks_size": 1000, "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 500, "fps": V3_FPS, "splits": {"train": f"0:{len(V3_LENGTHS)}"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            "features": features}
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    # as pandas writes DataFrame({"task_index": ...}, index=tasks): the unnamed index becomes a column
    tasks = pa.table({"task_index": pa.array([0, 1], pa.int64()), "__index_level_0__": TASKS})
    pandas_meta = {"index_columns": ["__index_level_0__"], "columns": []}
    tasks = tasks.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
    pq.write_table(tasks, root / "meta" / "tasks.parquet")
    rows, offset = [], 0
    for file in sorted(set(V3_FILES)):
        members = [e for e, f in enumerate(V3_FILES) if f == file]
        tables, videos, start = [], {TOP: [], WRIST: []}, 0.0
        for e in members:
            n = V3_LENGTHS[e]
            tables.append(frame_table(e, n, V3_FPS, offset, V3_TASKS[e], lambda d: pa.list_(pa.float32())))
            row = {"episode_index": e, "tasks": [TASKS[V3_TASKS[e]]], "length": n, "data/chunk_index": 0,
                   "data/file_index": file, "dataset_from_index": offset, "dataset_to_index": offset + n}
            for camera in (TOP, WRIST):
                videos[camera].append(make_frames(n, e, camera))
                row |= {f"videos/{camera}/chunk_index": 0, f"videos/{camera}/file_index": file,
                        f"videos/{camera}/from_timestamp": start, f"videos/{camera}/to_timestamp": start + n / V3_FPS}
            row |= {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0, "stats/action/mean": [0.0] * 7}
            rows.append(row)
            start += n / V3_FPS
            offset += n
        path = root / f"data/chunk-000/file-{file:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.concat_tables(tables), path)
        for camera in (TOP, WRIST):
            write_video(root / f"videos/{camera}/chunk-000/file-{file:03d}.mp4", np.concatenate(videos[camera]),
                        V3_FPS, codec, options)
    pq.write_table(pa.Table.from_pylist(rows), root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")


@pytest.fixture(scope="module")
def v21(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("lerobot") / "toyset"
    write_v21(root)
    return root


@pytest.fixture(scope="module")
def v30(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("lerobot") / "toyset_v3"
    write_v30(root)
    return root


@pytest.fixture(scope="module")
def v30_av1(tmp_path_factory) -> Path:
    """The v3.0 set with its videos written as the current lerobot release writes them (AV1)."""
    try:
        av.codec.Codec(LEROBOT_AV1["codec"], "w")
    except Exception:  # noqa: BLE001 - this FFmpeg lacks SVT-AV1
        pytest.skip("PyAV has no libsvtav1 encoder")
    root = tmp_path_factory.mktemp("lerobot") / "toyset_av1"
    write_v30(root, **LEROBOT_AV1)
    return root


def assert_frames_match(got: np.ndarray, written: np.ndarray, tolerance: float) -> None:
    """Close to the written frames (lossy codec), and each one nearest its own frame, not a neighbour."""
    assert got.shape == written.shape and got.dtype == np.uint8
    error = np.abs(got.astype(np.float32) - written.astype(np.float32))
    assert error.mean() < tolerance, error.mean()
    mse = ((got[:, None].astype(np.float32) - written[None].astype(np.float32)) ** 2).mean(axis=(2, 3, 4))
    assert (mse.argmin(axis=1) == np.arange(len(got))).all()


def pad(x: np.ndarray, dim: int) -> np.ndarray:
    return np.concatenate([x, np.zeros((len(x), dim - x.shape[1]), x.dtype)], axis=1)


def test_v21_reader_native_frames_states_actions_tasks(v21):
    data = LeRobotDataset(v21)
    assert data.version == "v2.1" and data.fps == V21_FPS and data.episode_indices() == [0, 1, 2]
    assert data.video_keys == [TOP, WRIST] and data.camera_key() == TOP and data.camera_key("wrist") == WRIST
    with pytest.raises(LeRobotFormatError, match="observation.images.top"):
        data.camera_key("side")
    for e, n in enumerate(V21_LENGTHS):
        raw = data.episode(e)
        state, action = ramps(e, n)
        assert_frames_match(raw.frames, make_frames(n, e), tolerance=TOLERANCE)
        np.testing.assert_array_equal(raw.states, state)
        np.testing.assert_array_equal(raw.actions, action)
        assert raw.task == TASKS[V21_TASKS[e]] and raw.tasks == [TASKS[V21_TASKS[e]]]
    assert_frames_match(data.frames(1, "wrist"), make_frames(V21_LENGTHS[1], 1, WRIST), tolerance=TOLERANCE)


def test_v21_episodes_resampled_resized_padded(v21):
    got = list(episodes(v21, M, fps=10))
    assert [ep.name for ep in got] == ["toyset-ep000000", "toyset-ep000001", "toyset-ep000002"]
    for e, ep in enumerate(got):
        n = V21_LENGTHS[e]
        state, action = ramps(e, n)
        assert ep.kind == "robot" and ep.annotations is None and ep.fps == 10.0
        assert ep.dataset == "toyset" and ep.embodiment == "toy_arm" and ep.instruction == TASKS[V21_TASKS[e]]
        layout = ep.meta.pop("layout")
        assert ep.meta == {"lerobot_episode": e, "source_fps": 20.0, "frame_step": 2, "camera": TOP,
                           "state_valid": [True] * 6 + [False], "action_valid": [True] * 7}
        assert layout["state"] == {"spec": None, "source_dim": 6, "model_dim": 7, "names": [f"s{i}" for i in range(6)]}
        assert ep.frames.shape == ((n + 1) // 2, M.image_height, M.image_width, 3)
        expected = resize_frames(make_frames(n, e)[::2], M.image_height, M.image_width)
        assert_frames_match(ep.frames, expected, TOLERANCE)
        np.testing.assert_array_equal(ep.states, pad(state[::2], M.action.state_dim))  # 6 -> 7, zero at the end
        np.testing.assert_array_equal(ep.actions, action[::2])
    crop = next(episodes(v21, M, fps=20, fit="crop", indices=[1]))
    assert crop.fps == 20.0 and crop.meta["frame_step"] == 1 and len(crop.frames) == V21_LENGTHS[1]
    centred = make_frames(V21_LENGTHS[1], 1)[:, :, (W - H) // 2:(W - H) // 2 + H]  # 80 x 80 centre
    assert_frames_match(crop.frames, resize_frames(centred, M.image_height, M.image_width), TOLERANCE)


def test_v30_reader_of_the_current_lerobot_release_s_av1_videos(v30_av1):
    data = LeRobotDataset(v30_av1)
    with av.open(str(data.video_span(0)[0])) as container:
        assert container.streams.video[0].codec_context.name in ("libdav1d", "av1", "libaom-av1")
    for e, n in enumerate(V3_LENGTHS):  # episode 1 starts mid-file, between the 2-frame keyframes
        assert_frames_match(data.episode(e).frames, make_frames(n, e), tolerance=TOLERANCE)
    assert_frames_match(data.frames(1, WRIST), make_frames(V3_LENGTHS[1], 1, WRIST), tolerance=TOLERANCE)


def test_v30_reader(v30):
    data = LeRobotDataset(v30)
    assert data.version == "v3.0" and data.episode_indices() == [0, 1, 2]
    assert data.tasks() == dict(enumerate(TASKS))
    for e, n in enumerate(V3_LENGTHS):
        raw = data.episode(e)
        state, action = ramps(e, n)
        assert_frames_match(raw.frames, make_frames(n, e), tolerance=TOLERANCE)  # ep 1 starts mid-file
        np.testing.assert_array_equal(raw.states, state)
        np.testing.assert_array_equal(raw.actions, action)
        assert raw.task == TASKS[V3_TASKS[e]]
    assert_frames_match(data.frames(1, WRIST), make_frames(V3_LENGTHS[1], 1, WRIST), tolerance=TOLERANCE)
    ep = next(episodes(v30, M, camera="wrist", fps=10, dataset_name="v3.set", embodiment="arm", indices=[1]))
    assert ep.name == "v3_set-ep000001" and ep.dataset == "v3.set" and ep.embodiment == "arm"
    assert ep.frames.shape == (V3_LENGTHS[1], M.image_height, M.image_width, 3)
    np.testing.assert_array_equal(ep.actions, ramps(1, V3_LENGTHS[1])[1])


def test_build_shards_read_back_and_rerun_skips(v21, tmp_path):
    out = tmp_path / "out"
    argv = ["--toy", "--root", str(v21), "--out", str(out), "--config", str(TOY), "--fps", "10",
            "--clips-per-episode", "2",
            "--episodes-per-shard", "2"]
    report = build_main(argv)
    # 10 fps: 20, 17 and 11 frames; a clip needs 13 (frames before the episode repeat frame 0)
    assert report["episodes"] == 3 and report["samples"] == {"robot": 4, "human": 0}
    shards = sorted((out / "robot").glob("*.tar"))
    assert [p.name for p in shards] == ["toyset-000000.tar"]
    stats = load_stats(out / "stats.json")
    assert list(stats) == ["toyset"]
    mean = {k: np.array(stats["toyset"][k]["mean"]) for k in ("action", "state")}
    std = {k: np.array(stats["toyset"][k]["std"]) for k in ("action", "state")}
    std = {k: np.where(v < MIN_STD, 1.0, v) for k, v in std.items()}

    source = {"name": "toyset", "kind": "robot", "shards": str(out / "robot" / "*.tar")}
    stream = SampleStream([source], 0, 1, 0, M, stats=str(out / "stats.json"), buffer_size=1,
                          affordance_optional=True)
    seen = {}
    for _ in range(4):
        sample = next(stream)
        seen[sample["__key__"]] = sample
    assert sorted(seen) == ["toyset-ep000000-c0000", "toyset-ep000000-c0007", "toyset-ep000001-c0000",
                            "toyset-ep000001-c0004"]
    P = M.history_frames
    for key, sample in seen.items():
        meta = sample["meta"]
        assert "afd" not in sample and "heat" not in sample
        assert sample["rgb"].shape == (M.latent_channels, M.history_slots + M.future_slots, M.latent_height,
                                       M.latent_width)
        assert sample["text"].ndim == 2 and sample["text"].shape[1] == M.world.text_dim
        assert sample["state"].shape == (M.action.state_dim,)
        assert sample["action"].shape == (M.action.chunk, M.action.action_dim)
        e = meta["lerobot_episode"]
        assert meta["instruction"] == TASKS[V21_TASKS[e]] and meta["fps"] == 10.0 and meta["source"] == "robot"
        assert len(meta["frames"]) == clip_frames(M) and meta["frames"][P - 1] == meta["current_frame"]
        state, action = ramps(e, V21_LENGTHS[e])
        rows = np.array(meta["frames"][P - 1:P - 1 + M.action.chunk]) * meta["frame_step"]  # source parquet rows
        got_action = sample["action"].numpy() * std["action"] + mean["action"]
        np.testing.assert_allclose(got_action, action[rows], rtol=1e-5, atol=1e-5)
        got_state = sample["state"].numpy() * std["state"] + mean["state"]
        np.testing.assert_allclose(got_state, pad(state[rows[:1]], M.action.state_dim)[0], rtol=1e-5, atol=1e-5)
    stream.close()

    finished = sorted(out.glob("robot/*.tar")) + sorted(out.glob("reports/*.json"))
    mtimes = {p: p.stat().st_mtime_ns for p in finished}
    assert build_main(argv) == report
    assert {p: p.stat().st_mtime_ns for p in finished} == mtimes
    with pytest.raises(SettingsChanged, match="fps"):
        build_main([*argv[:-6], "--fps", "20", *argv[-4:]])


def test_malformed_datasets_give_clear_errors(v21, tmp_path):
    def broken(edit) -> Path:
        root = tmp_path / f"broken{len(list(tmp_path.iterdir()))}"
        (root / "meta").mkdir(parents=True)
        info = json.loads((v21 / "meta" / "info.json").read_text())
        if edit is None:
            (root / "meta" / "info.json").write_text("{not json")
        else:
            edit(info)
            (root / "meta" / "info.json").write_text(json.dumps(info))
        return root

    cases = [(lambda i: i.pop("fps"), "'fps'"),
             (lambda i: i.update(fps="fast"), "'fps'"),
             (lambda i: i.pop("data_path"), "'data_path'"),
             (lambda i: i.update(codebase_version="v1.6"), "v1.6"),
             (lambda i: i["features"]["action"].pop("shape"), r"features\['action'\]\['shape'\]"),
             (lambda i: i.update(data_path="data/{episode_index.real}.parquet"), "episode_index.real"),
             (None, "not valid JSON")]
    for edit, message in cases:
        with pytest.raises(LeRobotFormatError, match=message) as caught:
            data = LeRobotDataset(broken(edit))
            data.data_path(0)
        assert "info.json" in str(caught.value)
    with pytest.raises(LeRobotFormatError, match="is not a LeRobot data set"):
        LeRobotDataset(tmp_path / "nothing")
    small = toy_config("model.action.state_dim=5").model
    with pytest.raises(LeRobotFormatError, match=r"has 6 dimensions \(s0, .*s5\), more than the model's 5"):
        next(episodes(v21, small))
    short = tmp_path / "short"
    shutil.copytree(v21, short)
    write_video(short / f"videos/chunk-000/{TOP}/episode_000000.mp4", make_frames(30, 0), V21_FPS)
    with pytest.raises(LeRobotFormatError, match="episode_000000.mp4 has no frame"):
        LeRobotDataset(short).episode(0)


def test_build_without_toy_refuses_toy_data_and_says_what_to_pass(v21, tmp_path):
    from awam_dist.data.build import UnsafeBuild

    out = tmp_path / "out"
    with pytest.raises(UnsafeBuild) as info:
        build_main(["--root", str(v21), "--out", str(out)])  # the paper config, but no encoders
    message = str(info.value)
    assert "--vae DIR --text-encoder DIR" in message and "--toy" in message and "has toy shapes" not in message
    with pytest.raises(UnsafeBuild) as info:
        build_main(["--root", str(v21), "--out", str(out), "--config", str(TOY), "--vae", "v", "--text-encoder", "t"])
    assert "toy shapes (64 x 64 frames" in str(info.value) and "--config configs/stage1_paper.yaml" in str(info.value)
    assert not out.exists()


def test_parts_give_the_files_of_one_build(v21, tmp_path):
    args = ["--toy", "--root", str(v21), "--config", str(TOY), "--fps", "10", "--clips-per-episode", "2",
            "--episodes-per-shard", "1"]
    whole, parted = tmp_path / "whole", tmp_path / "parted"
    report = build_main([*args, "--out", str(whole)])
    first = build_main([*args, "--out", str(parted), "--part", "0/2"])
    assert first == {"part": [0, 2], "units": 2, "pending": 1} and not (parted / "stats.json").exists()
    assert build_main([*args, "--out", str(parted), "--part", "1/2"]) == report
    files = sorted(p.relative_to(whole) for p in whole.rglob("*") if p.is_file() and "encoders" not in p.parts)
    assert files == sorted(p.relative_to(parted) for p in parted.rglob("*") if p.is_file() and "encoders" not in p.parts)
    assert [str(f) for f in files if f.suffix == ".tar"] == [f"robot/toyset-00000{i}.tar" for i in (0, 1)]
    for f in files:  # same samples byte for byte, same statistics, same reports
        assert (whole / f).read_bytes() == (parted / f).read_bytes(), f
    with pytest.raises(SystemExit):
        build_main([*args, "--out", str(parted), "--part", "2/2"])


def write_image_dataset(root: Path) -> None:
    """A v2.1 data set whose two cameras are image features (PNG bytes in the parquet), 2 episodes at 10 fps."""
    import io

    from PIL import Image

    def png(frame: np.ndarray) -> bytes:
        buffer = io.BytesIO()
        Image.fromarray(frame).save(buffer, format="PNG")
        return buffer.getvalue()

    lengths, fps = (16, 14), 10
    image = {"dtype": "image", "shape": [H, W, 3], "names": ["height", "width", "channel"]}
    features = {**base_features(fps), TOP: image, WRIST: image}
    info = {"codebase_version": "v2.1", "robot_type": "toy_arm", "total_episodes": 2, "total_frames": sum(lengths),
            "total_tasks": 1, "total_videos": 0, "chunks_size": 1000, "fps": fps,
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": None, "features": features}
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(info))
    (root / "meta" / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": TASKS[0]}) + "\n")
    struct = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    offset = 0
    for e, n in enumerate(lengths):
        table = frame_table(e, n, fps, offset, 0, lambda d: pa.list_(pa.float32(), d))
        for camera in (TOP, WRIST):
            cells = [{"bytes": png(f), "path": None} for f in make_frames(n, e, camera)]
            table = table.append_column(camera, pa.array(cells, type=struct))
        path = root / f"data/chunk-000/episode_{e:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
        offset += n


def test_image_dataset_with_cameras_chosen_by_name(tmp_path):
    root = tmp_path / "imageset"
    write_image_dataset(root)
    data = LeRobotDataset(root)
    assert data.camera_keys == [TOP, WRIST] and data.video_keys == [] and data.camera_key("wrist") == WRIST
    with pytest.raises(LeRobotFormatError, match="no camera 'side'.*observation.images.wrist"):
        data.camera_key("side")
    for camera in (TOP, WRIST):
        raw = data.episode(1, camera.rsplit(".", 1)[1])
        np.testing.assert_array_equal(raw.frames, make_frames(14, 1, camera))  # PNG is lossless
    got = list(episodes(root, M, "wrist", fps=10))
    assert [len(e.frames) for e in got] == [16, 14] and got[0].meta["camera"] == WRIST
    np.testing.assert_array_equal(got[1].frames, resize_frames(make_frames(14, 1, WRIST), M.image_height,
                                                               M.image_width))
    report = build_main(["--toy", "--root", str(root), "--out", str(tmp_path / "out"), "--config", str(TOY),
                         "--camera", "wrist", "--clips-per-episode", "1"])
    assert report["samples"]["robot"] == 2


POINT = "observation.affordance_point"


def interaction_point(episode: int, n: int) -> np.ndarray:
    """(x, y, visible) per source row, in the 96 x 80 source frame: a point moving right and down, absent (NaN or
    visible 0) in episode 0's rows 0-9."""
    t = np.arange(n, dtype=np.float32)
    values = np.stack([20 + 1.5 * t + episode, 15 + 0.8 * t, np.ones(n, np.float32)], axis=1)
    if episode == 0:
        values[:5, :2] = np.nan
        values[5:10, 2] = 0.0
    return values


@pytest.fixture(scope="module")
def v21_points(v21, tmp_path_factory) -> Path:
    """The v2.1 data set with a simulator's per-frame interaction-point feature beside its state and action."""
    root = tmp_path_factory.mktemp("lerobot") / "toyset_points"
    shutil.copytree(v21, root)
    info = json.loads((root / "meta" / "info.json").read_text())
    info["features"][POINT] = {"dtype": "float32", "shape": [3], "names": ["x", "y", "visible"]}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    for e, n in enumerate(V21_LENGTHS):
        path = root / f"data/chunk-000/episode_{e:06d}.parquet"
        table = pq.read_table(path)
        pq.write_table(table.append_column(POINT, pa.array(list(interaction_point(e, n)), pa.list_(pa.float32(), 3))),
                       path)
    return root


@pytest.mark.parametrize("fit", ["stretch", "crop"])
def test_interaction_points_map_to_the_frame_as_the_pixels_do(fit):
    """A bright pixel at a source point lands, after resize_frames, where source_to_frame puts the point."""
    from awam_dist.data.sources.lerobot import source_to_frame

    for x, y in ((20, 15), (70, 60), (50, 8)):
        frame = np.zeros((1, 80, 96, 3), np.uint8)
        frame[0, y - 1:y + 2, x - 1:x + 2] = 255  # a 3 x 3 dot centred on (x, y)
        resized = resize_frames(frame, M.image_height, M.image_width, fit)[0, ..., 0].astype(np.float64)
        ys, xs = np.mgrid[:M.image_height, :M.image_width]
        centre = np.array([(xs * resized).sum(), (ys * resized).sum()]) / resized.sum()
        mapped = source_to_frame(np.array([x, y], np.float64), (80, 96), (M.image_height, M.image_width), fit)
        np.testing.assert_allclose(mapped, centre, atol=0.35)


def test_interaction_point_feature_annotates_the_episodes_and_the_shards(v21_points, tmp_path):
    """--affordance FEATURE: per kept row an annotation at the mapped point (absent where the feature says so);
    the built clips carry afd fields peaked there, afd_valid false where the point was absent."""
    from awam_dist.data.sources.lerobot import source_to_frame

    got = list(episodes(v21_points, M, fps=10, affordance_key=POINT))
    assert [len(e.annotations) for e in got] == [len(e.frames) for e in got]
    step = got[0].meta["frame_step"]
    for e, episode in enumerate(got):
        values = interaction_point(e, V21_LENGTHS[e])[::step]
        for j, annotation in enumerate(episode.annotations):
            assert annotation.time == j
            present = values[j, 2] > 0 and np.isfinite(values[j, :2]).all()
            assert bool(annotation.point_visible[0]) == present
            if present:
                np.testing.assert_allclose(annotation.points[0], source_to_frame(
                    values[j, :2].astype(np.float64), (H, W), (M.image_height, M.image_width), "stretch"))
    with pytest.raises(LeRobotFormatError, match="no feature 'observation.missing'"):
        next(episodes(v21_points, M, fps=10, affordance_key="observation.missing"))
    with pytest.raises(LeRobotFormatError, match="multiple of 3"):
        next(episodes(v21_points, M, fps=10, affordance_key="action"))

    out = tmp_path / "out"
    report = build_main(["--toy", "--root", str(v21_points), "--out", str(out), "--config", str(TOY), "--fps", "10",
                         "--clips-per-episode", "2", "--affordance", POINT])
    assert report["samples"]["robot"] >= 3
    stream = SampleStream([{"name": "toyset", "kind": "robot", "shards": str(out / "robot" / "*.tar")}], 0, 1, 0, M,
                          stats=str(out / "stats.json"), buffer_size=1)
    P, checked, absent = M.history_frames, 0, 0
    for _ in range(report["samples"]["robot"]):
        sample = next(stream)
        meta, fields = sample["meta"], sample["afd"].numpy()
        values = interaction_point(meta["lerobot_episode"], V21_LENGTHS[meta["lerobot_episode"]])
        assert "heat" in sample and len(meta["afd_valid"]) == len(fields)
        for t, frame in enumerate(meta["frames"][P:]):
            x, y, visible = values[frame * meta["frame_step"]]
            if not (visible > 0 and np.isfinite([x, y]).all()):
                assert not meta["afd_valid"][t] and fields[t].max() == 0
                absent += 1
                continue
            assert meta["afd_valid"][t]
            peak = np.unravel_index(np.argmax(fields[t]), fields[t].shape)[::-1]
            want = source_to_frame(np.array([x, y], np.float64), (H, W), (M.image_height, M.image_width), "stretch")
            assert np.abs(np.array(peak) - want).max() <= 1.0
            checked += 1
    stream.close()
    assert checked and absent


def test_a_failed_build_never_blocks_a_corrected_rerun_and_force_starts_over(v21_points, tmp_path, caplog):
    """build.json is written when the first unit is finished: a build that fails on its first unit leaves none, so
    the corrected command runs into the same --out; once a unit is finished other settings are refused, naming
    --force, which starts over."""
    out = tmp_path / "out"
    base = ["--toy", "--root", str(v21_points), "--out", str(out), "--config", str(TOY), "--fps", "10",
            "--clips-per-episode", "1"]
    with pytest.raises(BuildRefused, match="multiple of 3"):
        build_main([*base, "--affordance", "action"])  # a 7-wide feature: not (x, y, visible) points
    assert not out.exists()  # refused before any work: no encoders, no settings
    out.mkdir()
    (out / "build.json").write_text(json.dumps({"builder": "lerobot", "fps": 5.0}))  # as an older builder left it
    with caplog.at_level("WARNING"):
        first = build_main([*base, "--affordance", POINT])
    assert "finished no unit; starting over" in caplog.text
    assert json.loads((out / "build.json").read_text())["affordance_key"] == POINT
    with pytest.raises(SettingsChanged, match="affordance_key.*--force"):
        build_main(base)
    with pytest.raises(SystemExit):  # parts would remove each other's work
        build_main([*base, "--force", "--part", "0/2"])
    plain = build_main([*base, "--force"])
    assert plain["samples"]["robot"] == first["samples"]["robot"] and "affordance_key" not in json.loads(
        (out / "build.json").read_text())
    stream = SampleStream([{"name": "toyset", "kind": "robot", "shards": str(out / "robot" / "*.tar")}], 0, 1, 0, M,
                          stats=str(out / "stats.json"), buffer_size=1, affordance_optional=True)
    assert "afd" not in next(stream)  # the forced rebuild's clips, not the earlier ones with fields
    stream.close()


def test_the_metadata_is_checked_before_any_work_and_check_prints_the_plan(v21_points, tmp_path, capsys):
    """Every problem that info.json shows is one line, found before any encoder or frame (nothing is written); the
    console script prints them without a traceback; --check prints the plan and builds nothing."""
    import subprocess
    import sys

    narrow = tmp_path / "narrow.yaml"
    narrow.write_text(json.dumps({"defaults": [str(TOY)], "model": {"action": {"state_dim": 4}}}))
    out = tmp_path / "out"
    bad = ["--toy", "--root", str(v21_points), "--out", str(out), "--config", str(narrow), "--camera", "side",
           "--affordance", "action"]
    with pytest.raises(BuildRefused) as refused:
        build_main(bad)
    problems = refused.value.problems
    assert len(problems) == 3 and not out.exists()
    assert all(p.startswith(f"{v21_points}: ") and str(v21_points) not in p[len(str(v21_points)) + 2:]
               for p in problems)  # each names the data set once
    assert any("no camera 'side'" in p for p in problems)
    assert any("state 'observation.state': the source has 6 dimensions (s0, s1, s2, s3, s4, s5), more than the "
               "model's 4: choose the ones to keep" in p for p in problems)
    assert any("'action' is float32 [7]" in p and "multiple of 3" in p for p in problems)
    proc = subprocess.run([sys.executable, str(Path(__file__).parents[1] / "tools" / "build_lerobot.py"), *bad],
                          capture_output=True, text=True, timeout=120)
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error: ")]
    assert proc.returncode == 2 and len(errors) == 3 and "Traceback" not in proc.stderr, proc.stderr

    plan = build_main(["--toy", "--root", str(v21_points), "--out", str(out), "--config", str(TOY), "--fps", "10",
                       "--affordance", POINT, "--check"])["plan"]
    printed = capsys.readouterr().out
    assert printed.splitlines() == plan and not out.exists()
    assert f"camera {TOP} (video, {H} x {W}) -> {M.image_height} x {M.image_width} (stretch)" in plan
    assert "frames: every 2 row(s) from row 0 -> 10 fps (asked 10)" in plan
    names = [f"s{i}" for i in range(6)]
    at = plan.index(f"state: observation.state [6] {names} -> model state [7], layout 'identity':")
    assert plan[at + 1:at + 8] == [f"  model {i} <- s{i}" for i in range(6)] + [
        "  model 6: padding (no loss on actions, zero state)"]
    assert M.action.state_dim == 7
    assert f"affordance: {POINT}, 1 interaction point(s) per frame -> afd/heat fields" in plan
    assert plan[-1].endswith("shards: 1 of up to 4 episodes")
