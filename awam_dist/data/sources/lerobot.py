"""LeRobot-format data sets on a local path, read as robot :class:`~awam_dist.data.clips.Episode` objects.

A LeRobot data set (Hugging Face ``lerobot``) is a directory with ``meta/info.json`` (codebase
version, fps, features, path templates), per-frame tables in parquet (``observation.state``,
``action``, ``timestamp``, ``frame_index``, ``episode_index``, ``task_index``, ...), one mp4
stream per camera feature (``observation.images.<cam>``, dtype ``video``) and task strings.
Two layouts are read:

- **v2.0 / v2.1**: one parquet and one mp4 per camera per episode, at
  ``data_path`` / ``video_path`` filled with ``episode_chunk = episode_index // chunks_size``,
  ``episode_index`` and ``video_key``; episodes from ``meta/episodes.jsonl`` (else
  ``range(total_episodes)``), tasks from ``meta/tasks.jsonl`` (``{"task_index", "task"}``).
  v2.1 differs from v2.0 only by per-episode statistics, which are not read here.
- **v3.0**: several episodes per file. ``meta/episodes/chunk-*/file-*.parquet`` gives, per
  episode, ``data/chunk_index`` and ``data/file_index`` (its parquet file, whose rows are
  selected by ``episode_index``) and, per camera, ``videos/<key>/chunk_index``,
  ``videos/<key>/file_index``, ``videos/<key>/from_timestamp`` and ``to_timestamp`` (its span in
  a concatenated mp4); a frame's video time is ``from_timestamp + timestamp``. Tasks come from
  ``meta/tasks.parquet`` (the task string is the pandas index column, ``task`` or
  ``__index_level_0__``, beside ``task_index``).

Cameras are features of dtype ``video`` (mp4 files as above) or ``image`` (frames stored in the
parquet column as Hugging Face ``Image`` structs ``{bytes, path}``: encoded PNG/JPEG bytes, or a
path relative to the data set root when the bytes are null); a data set may have several, of
either kind. Other versions (v1.x, unknown ones) raise :class:`LeRobotFormatError` naming the
version. Only JSON, parquet (pyarrow, no pandas objects rebuilt), mp4 (PyAV) and images (Pillow)
are read; nothing is unpickled.

**Choices** made when turning a LeRobot episode into an Episode (:func:`episodes`):

- camera: the ``camera`` argument (a full feature key or the part after
  ``observation.images.``), default the first camera feature (video or image) in ``info.json`` order;
- frames: an image feature's frame is its row's image; a video is decoded with PyAV to RGB, each
  video frame matched to a parquet row by time (the
  nearest frame within 0.4 / fps of the row's timestamp, else an error naming the video); both are
  resized to the model's ``image_height x image_width`` with ``torch.nn.functional.interpolate``
  (bilinear, ``antialias=True``, rounded to uint8). ``fit="stretch"`` (default) resizes the
  whole frame, changing the aspect ratio if it differs; ``fit="crop"`` first cuts the
  largest centred region of the model's aspect ratio;
- fps: every ``step = max(1, round(source_fps / fps))``-th row from row 0 is kept, so the
  episode's fps is ``source_fps / step`` (recorded as ``Episode.fps``; a warning is logged when
  it misses the target by more than 1%; no upsampling). States and actions are those of the
  kept rows. For absolute actions (target positions) this is exact; for **delta actions it is
  approximate**: a kept action is one source step's delta, not the sum over the ``step`` rows
  it now stands for;
- state/action: ``observation.state`` and ``action`` (overridable), mapped into the model's ``action.state_dim`` /
  ``action.action_dim`` vectors by a layout (data/layout.py; ``state``/``action``: selection by info.json's
  dimension names or by index, Euler/quaternion and gripper-range conversions; default the identity, zero-padded
  at the end), float32. The layout and its per-dimension validity travel in every clip's meta (``layout``,
  ``state_valid``, ``action_valid``) and in stats.json: padded action dimensions get no loss, padded state
  dimensions are zero at the input, and a policy answers in the source's own layout. A source wider than the
  model without a layout, and joint-space actions without a declared one, are refused with the options;
- instruction: the task string of the episode's first row (``task_index``), else the first of
  the episode's listed tasks; an episode with several tasks keeps them in ``meta["tasks"]``;
- name ``<dataset>-ep<episode_index:06d>`` with every character outside ``[A-Za-z0-9_-]`` of the
  data set name replaced by ``_`` (episode names prefix sample keys and must not hold '.');
- kind ``robot``. No annotations (Stage II robot data: the clips carry no afd/heat) unless
  ``affordance_key`` names a per-frame **interaction-point feature**: float ``[3 k]``, k points of
  ``(x, y, visible)`` in the camera's source pixels (pixel-centre coordinates of the frame that
  info.json's camera ``shape`` declares). A simulator writes it from object state (the
  contact or goal point projected through its camera, as the MetaWorld builder does); a point with
  ``visible`` <= 0 or a non-finite coordinate is absent in that frame. The points are mapped to the
  model's frame as the frames are (stretch, or the centred crop) and become the episode's
  ``FrameAnnotation`` per kept row, so the clips get afd/heat fields and ``afd_valid`` as any
  annotated source (data/clips.py);
  ``Episode.meta`` adds ``lerobot_episode``, ``source_fps``, ``frame_step`` (a clip's frame j is
  source row ``frames[j] * frame_step``) and ``camera``.
"""

from __future__ import annotations

import io
import json
import logging
import math
import re
import string
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import torch
import torch.nn.functional as F
from PIL import Image

from awam_dist.config import ModelConfig
from awam_dist.data.clips import Episode
from awam_dist.data.layout import LayoutError, RobotLayout, VectorLayout, joint_space
from awam_dist.data.sampler import ROBOT
from awam_dist.data.targets import FrameAnnotation

log = logging.getLogger(__name__)

INFO = "meta/info.json"
EPISODES_JSONL = "meta/episodes.jsonl"
TASKS_JSONL = "meta/tasks.jsonl"
TASKS_PARQUET = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
IMAGE_PREFIX = "observation.images."
STATE_KEY, ACTION_KEY = "observation.state", "action"
V2_VERSIONS, V3_VERSIONS = ("v2.0", "v2.1"), ("v3.0",)
FITS = ("stretch", "crop")
MATCH_TOLERANCE = 0.4  # of a frame period: a row's video frame must lie this close to its timestamp


class LeRobotFormatError(ValueError):
    """A LeRobot data set that is malformed, of an unsupported version, or lacks what was asked for."""


@dataclass(frozen=True)
class EpisodeRecord:
    """What the episode metadata says about one episode (``location``: v3.0 file indices and spans)."""

    index: int
    length: int | None = None
    tasks: tuple[str, ...] = ()
    location: dict = field(default_factory=dict)


@dataclass
class RawEpisode:
    """One LeRobot episode as read: the kept rows' frames, raw states and actions, and its task text."""

    index: int
    rows: np.ndarray  # [n] indices of the kept rows among the episode's rows (frame_index order)
    frames: np.ndarray  # [n, h, w, 3] uint8
    states: np.ndarray  # [n, d_s] float32, as stored (no padding)
    actions: np.ndarray  # [n, d_A] float32, as stored
    task: str
    tasks: list[str]


def safe_name(text: str) -> str:
    """``text`` with every character outside ``[A-Za-z0-9_-]`` replaced by ``_`` (for keys and shard names)."""
    return re.sub(r"[^A-Za-z0-9_-]", "_", text) or "_"


def _fill(template: str, what: str, source: Path, **values) -> str:
    """``template.format(**values)`` allowing only plain ``{name}`` / ``{name:spec}`` fields of ``values``."""
    for _, name, _, conversion in string.Formatter().parse(template):
        if name is None:
            continue
        if name not in values or conversion:
            raise LeRobotFormatError(f"{source}: '{what}' template {template!r} uses field {{{name}}}; "
                                     f"expected only {', '.join('{' + k + '}' for k in values)}")
    return template.format(**values)


def _version(info: dict, path: Path) -> str:
    version = info.get("codebase_version")
    if not isinstance(version, str):
        raise LeRobotFormatError(f"{path}: key 'codebase_version' is missing or not a string")
    if version in V2_VERSIONS + V3_VERSIONS:
        return version
    raise LeRobotFormatError(f"{path}: codebase_version {version!r} is not supported (supported: "
                             f"{', '.join(V2_VERSIONS + V3_VERSIONS)}; convert older data sets with lerobot's "
                             "conversion scripts)")


def _positive_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def validate_info(info, path: Path) -> str:
    """Check the keys of ``meta/info.json`` that the reader uses; returns the codebase version."""
    if not isinstance(info, dict):
        raise LeRobotFormatError(f"{path}: must hold a JSON object, not {type(info).__name__}")
    version = _version(info, path)
    fps = info.get("fps")
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) or fps <= 0:
        raise LeRobotFormatError(f"{path}: key 'fps' must be a positive number, got {fps!r}")
    features = info.get("features")
    if not isinstance(features, dict) or not features:
        raise LeRobotFormatError(f"{path}: key 'features' must be a non-empty mapping of feature name to spec")
    for name, spec in features.items():
        if not isinstance(spec, dict) or not isinstance(spec.get("dtype"), str):
            raise LeRobotFormatError(f"{path}: features['{name}'] needs a string 'dtype'")
        shape = spec.get("shape")
        if not isinstance(shape, list) or not all(_positive_int(d) for d in shape):
            raise LeRobotFormatError(f"{path}: features['{name}']['shape'] must be a list of integers, got {shape!r}")
    if not isinstance(info.get("data_path"), str):
        raise LeRobotFormatError(f"{path}: key 'data_path' (the parquet path template) is missing or not a string")
    if any(spec["dtype"] == "video" for spec in features.values()) and not isinstance(info.get("video_path"), str):
        raise LeRobotFormatError(f"{path}: key 'video_path' is missing or not a string, but features have "
                                 "dtype 'video'")
    if not _positive_int(info.get("total_episodes")):
        raise LeRobotFormatError(f"{path}: key 'total_episodes' must be a non-negative integer, "
                                 f"got {info.get('total_episodes')!r}")
    if version in V2_VERSIONS and not (_positive_int(info.get("chunks_size")) and info["chunks_size"] > 0):
        raise LeRobotFormatError(f"{path}: key 'chunks_size' must be a positive integer, got "
                                 f"{info.get('chunks_size')!r}")
    return version


def _read_jsonl(path: Path) -> list[dict]:
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                row = json.loads(line)
            except ValueError as exc:
                raise LeRobotFormatError(f"{path}, line {number}: not valid JSON ({exc})") from None
            if not isinstance(row, dict):
                raise LeRobotFormatError(f"{path}, line {number}: must hold a JSON object")
            rows.append(row)
    return rows


def _matrix(table: pa.Table, name: str, source: Path) -> np.ndarray:
    """A numeric column (scalars or equal-length lists) as float32 ``[rows, d]``."""
    if name not in table.column_names:
        raise LeRobotFormatError(f"{source}: no column '{name}' (columns: {', '.join(table.column_names)})")
    column = table.column(name).combine_chunks()
    if column.null_count:
        raise LeRobotFormatError(f"{source}: column '{name}' has {column.null_count} null entries")
    n = len(column)
    if pa.types.is_fixed_size_list(column.type) or pa.types.is_list(column.type) or pa.types.is_large_list(
            column.type):
        lengths = pc.list_value_length(column).to_numpy(zero_copy_only=False) if n else np.zeros(0, np.int64)
        if n and (lengths != lengths[0]).any():
            raise LeRobotFormatError(f"{source}: column '{name}' has rows of different lengths")
        values = column.flatten()
        if not (pa.types.is_integer(values.type) or pa.types.is_floating(values.type)):
            raise LeRobotFormatError(f"{source}: column '{name}' holds {values.type} lists, not numbers")
        width = int(lengths[0]) if n else (column.type.list_size if pa.types.is_fixed_size_list(column.type) else 0)
        return values.to_numpy(zero_copy_only=False).astype(np.float32).reshape(n, width)
    if pa.types.is_integer(column.type) or pa.types.is_floating(column.type):
        return column.to_numpy(zero_copy_only=False).astype(np.float32).reshape(n, 1)
    raise LeRobotFormatError(f"{source}: column '{name}' has type {column.type}, expected numbers or lists of them")


def _ints(table: pa.Table, name: str, source: Path) -> np.ndarray | None:
    if name not in table.column_names:
        return None
    return _matrix(table, name, source)[:, 0].astype(np.int64)


def resize_frames(frames: np.ndarray, height: int, width: int, fit: str = "stretch") -> np.ndarray:
    """uint8 ``[n, H, W, 3]`` -> ``[n, height, width, 3]``: bilinear with antialiasing (see module docstring)."""
    if fit not in FITS:
        raise ValueError(f"fit must be one of {FITS}, got {fit!r}")
    n, h, w, _ = frames.shape
    if fit == "crop" and h * width != w * height:
        if w * height > h * width:  # too wide: keep the centred columns
            keep = max(1, round(h * width / height))
            frames = frames[:, :, (w - keep) // 2:(w - keep) // 2 + keep]
        else:
            keep = max(1, round(w * height / width))
            frames = frames[:, (h - keep) // 2:(h - keep) // 2 + keep]
    if frames.shape[1:3] == (height, width):
        return np.ascontiguousarray(frames)
    x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float()
    x = F.interpolate(x, size=(height, width), mode="bilinear", align_corners=False, antialias=True)
    return x.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).contiguous().numpy()


def decode_at(video: Path, times: np.ndarray, fps: float, start: float = 0.0, end: float = math.inf,
              size: tuple[int, int] | None = None, fit: str = "stretch") -> np.ndarray:
    """The frames of ``video`` nearest to ``times`` (seconds), uint8 ``[len(times), h, w, 3]``.

    Only ``[start, end)`` of the stream is decoded (after a seek to the keyframe before ``start``);
    each time needs a frame within ``MATCH_TOLERANCE / fps``. Frames are resized one at a time
    when ``size`` = (height, width) is given, so memory stays at the output size.
    """
    times = np.asarray(times, dtype=np.float64)
    tolerance = MATCH_TOLERANCE / fps
    order = np.argsort(times, kind="stable")
    sorted_times = times[order]
    out: list[np.ndarray | None] = [None] * len(times)
    error = np.full(len(times), np.inf)
    if not len(times):
        return np.zeros((0, *(size or (0, 0)), 3), np.uint8)
    try:
        container = av.open(str(video))
    except (av.FFmpegError, OSError) as exc:
        raise LeRobotFormatError(f"video {video} cannot be opened: {exc}") from None
    with container:
        if not container.streams.video:
            raise LeRobotFormatError(f"video {video} has no video stream")
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        if start > 0 and stream.time_base:
            container.seek(int(max(0.0, start - tolerance) / stream.time_base), stream=stream, backward=True,
                           any_frame=False)
        last = min(end, float(sorted_times[-1]) + tolerance)
        try:
            for frame in container.decode(stream):
                t = frame.time
                if t is None:
                    raise LeRobotFormatError(f"video {video}: a frame without a timestamp")
                if t > last + tolerance:
                    break
                if t < start - tolerance or t >= end:
                    continue
                i = int(np.searchsorted(sorted_times, t))
                rgb = None
                for j in (i - 1, i):
                    if 0 <= j < len(sorted_times) and abs(sorted_times[j] - t) <= tolerance:
                        k = order[j]
                        if abs(sorted_times[j] - t) < error[k]:
                            if rgb is None:
                                rgb = frame.to_ndarray(format="rgb24")
                                if size is not None:
                                    rgb = resize_frames(rgb[None], *size, fit=fit)[0]
                            out[k], error[k] = rgb, abs(sorted_times[j] - t)
        except av.FFmpegError as exc:
            raise LeRobotFormatError(f"video {video} cannot be decoded: {exc}") from None
    missing = [i for i, frame in enumerate(out) if frame is None]
    if missing:
        raise LeRobotFormatError(f"video {video} has no frame within {tolerance:.4f} s of t = "
                                 f"{times[missing[0]]:.4f} s ({len(missing)} of {len(times)} requested frames "
                                 "missing): the video is shorter than its parquet rows or their timestamps")
    return np.stack(out)


class LeRobotDataset:
    """A LeRobot data set directory (v2.0, v2.1 or v3.0): metadata, episodes, tables and frames."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        path = self.root / INFO
        if not path.is_file():
            raise LeRobotFormatError(f"{self.root} is not a LeRobot data set: {path} does not exist")
        try:
            info = json.loads(path.read_text())
        except ValueError as exc:
            raise LeRobotFormatError(f"{path}: not valid JSON ({exc})") from None
        self.version = validate_info(info, path)
        self.info = info
        self.fps = float(info["fps"])
        self.features: dict[str, dict] = info["features"]
        self.video_keys = [k for k, spec in self.features.items() if spec["dtype"] == "video"]
        self.image_keys = [k for k, spec in self.features.items() if spec["dtype"] == "image"]
        self.camera_keys = [k for k in self.features if k in self.video_keys or k in self.image_keys]
        self.robot_type = info.get("robot_type") if isinstance(info.get("robot_type"), str) else None
        self._records: dict[int, EpisodeRecord] | None = None
        self._tasks: dict[int, str] | None = None

    @property
    def is_v3(self) -> bool:
        return self.version in V3_VERSIONS

    # ------------------------------------------------------------------------------------------ metadata

    def camera_key(self, camera: str | None = None) -> str:
        """The camera feature (video or image) for ``camera`` (a full key or the name after ``observation.images.``)."""
        if not self.camera_keys:
            raise LeRobotFormatError(f"{self.root / INFO}: no feature has dtype 'video' or 'image' (no camera)")
        if camera is None:
            return self.camera_keys[0]
        for key in (camera, IMAGE_PREFIX + camera):
            if key in self.camera_keys:
                return key
        raise LeRobotFormatError(f"{self.root}: no camera '{camera}' (camera features: {', '.join(self.camera_keys)})")

    def records(self) -> dict[int, EpisodeRecord]:
        """Episode index -> what the episode metadata says (sorted by index)."""
        if self._records is None:
            self._records = dict(sorted((r.index, r) for r in (self._records_v3() if self.is_v3 else
                                                               self._records_v2())))
        return self._records

    def episode_indices(self) -> list[int]:
        return list(self.records())

    def _records_v2(self) -> Iterable[EpisodeRecord]:
        path = self.root / EPISODES_JSONL
        if not path.is_file():
            return [EpisodeRecord(i) for i in range(self.info["total_episodes"])]
        records = []
        for row in _read_jsonl(path):
            index, tasks = row.get("episode_index"), row.get("tasks", [])
            if not _positive_int(index):
                raise LeRobotFormatError(f"{path}: an entry lacks an integer 'episode_index': {row}")
            tasks = [tasks] if isinstance(tasks, str) else tasks
            records.append(EpisodeRecord(index, row.get("length") if _positive_int(row.get("length")) else None,
                                         tuple(str(t) for t in tasks or ())))
        return records

    def _records_v3(self) -> Iterable[EpisodeRecord]:
        files = sorted((self.root / EPISODES_DIR).glob("*/*.parquet"))
        if not files:
            raise LeRobotFormatError(f"{self.root}: codebase_version {self.version} needs episode metadata in "
                                     f"{self.root / EPISODES_DIR}/chunk-*/file-*.parquet; none found")
        records = []
        for path in files:
            names = [n for n in pq.read_schema(path).names if not n.startswith("stats/")]
            table = pq.read_table(path, columns=names)
            for name in ("episode_index", "data/chunk_index", "data/file_index"):
                if name not in table.column_names:
                    raise LeRobotFormatError(f"{path}: no column '{name}'")
            rows = table.to_pylist()
            for row in rows:
                location = {k: v for k, v in row.items() if k.startswith(("data/", "videos/"))}
                tasks = row.get("tasks") or []
                tasks = [tasks] if isinstance(tasks, str) else tasks
                length = row.get("length")
                records.append(EpisodeRecord(int(row["episode_index"]), int(length) if length is not None else None,
                                             tuple(str(t) for t in tasks), location))
        return records

    def tasks(self) -> dict[int, str]:
        """task_index -> task string (empty when the data set has no task table)."""
        if self._tasks is None:
            self._tasks = self._tasks_v3() if self.is_v3 else self._tasks_v2()
        return self._tasks

    def _tasks_v2(self) -> dict[int, str]:
        path = self.root / TASKS_JSONL
        if not path.is_file():
            return {}
        tasks = {}
        for row in _read_jsonl(path):
            if not _positive_int(row.get("task_index")) or not isinstance(row.get("task"), str):
                raise LeRobotFormatError(f"{path}: entries need an integer 'task_index' and a string 'task': {row}")
            tasks[row["task_index"]] = row["task"]
        return tasks

    def _tasks_v3(self) -> dict[int, str]:
        path = self.root / TASKS_PARQUET
        if not path.is_file():
            return {}
        table = pq.read_table(path)
        if "task_index" not in table.column_names:
            raise LeRobotFormatError(f"{path}: no column 'task_index'")
        candidates = ["task"]
        pandas = table.schema.pandas_metadata or {}
        candidates += [c for c in pandas.get("index_columns", []) if isinstance(c, str)]
        candidates += ["__index_level_0__"]
        candidates += [n for n in table.column_names if pa.types.is_string(table.schema.field(n).type)
                       or pa.types.is_large_string(table.schema.field(n).type)]
        text = next((c for c in candidates if c in table.column_names and c != "task_index"), None)
        if text is None:
            raise LeRobotFormatError(f"{path}: no column holds the task strings (columns: "
                                     f"{', '.join(table.column_names)})")
        indices = _ints(table, "task_index", path)
        return {int(i): str(t) for i, t in zip(indices, table.column(text).to_pylist())}

    # ------------------------------------------------------------------------------------------ per episode

    def record(self, episode: int) -> EpisodeRecord:
        try:
            return self.records()[episode]
        except KeyError:
            raise LeRobotFormatError(f"{self.root}: no episode {episode} (episodes "
                                     f"{min(self.records(), default='-')}..{max(self.records(), default='-')})"
                                     ) from None

    def _location(self, record: EpisodeRecord, name: str, source: Path):
        value = record.location.get(name)
        if value is None:
            raise LeRobotFormatError(f"{source}: episode {record.index} has no '{name}' in "
                                     f"{self.root / EPISODES_DIR}")
        return value

    def data_path(self, episode: int) -> Path:
        template = self.info["data_path"]
        if not self.is_v3:
            return self.root / _fill(template, "data_path", self.root / INFO,
                                     episode_chunk=episode // self.info["chunks_size"], episode_index=episode)
        record = self.record(episode)
        return self.root / _fill(template, "data_path", self.root / INFO,
                                 chunk_index=int(self._location(record, "data/chunk_index", self.root)),
                                 file_index=int(self._location(record, "data/file_index", self.root)))

    def video_span(self, episode: int, camera: str | None = None) -> tuple[Path, float, float]:
        """The mp4 holding ``episode`` for ``camera`` and the episode's [start, end) time in it (seconds)."""
        key = self.camera_key(camera)
        template = self.info["video_path"]
        if not self.is_v3:
            path = _fill(template, "video_path", self.root / INFO, episode_chunk=episode // self.info["chunks_size"],
                         episode_index=episode, video_key=key)
            return self.root / path, 0.0, math.inf
        record = self.record(episode)
        prefix = f"videos/{key}/"
        path = _fill(template, "video_path", self.root / INFO, video_key=key,
                     chunk_index=int(self._location(record, prefix + "chunk_index", self.root)),
                     file_index=int(self._location(record, prefix + "file_index", self.root)))
        start = float(self._location(record, prefix + "from_timestamp", self.root))
        end = record.location.get(prefix + "to_timestamp")
        return self.root / path, start, math.inf if end is None else float(end)

    def table(self, episode: int, columns: list[str] | None = None) -> pa.Table:
        """The episode's parquet rows in frame_index order (only ``columns`` plus bookkeeping, if given)."""
        path = self.data_path(episode)
        if not path.is_file():
            raise LeRobotFormatError(f"episode {episode}: its parquet file {path} does not exist")
        names = pq.read_schema(path).names
        if columns is not None:
            wanted = list(dict.fromkeys([*columns, "episode_index", "frame_index", "timestamp", "task_index"]))
            columns = [c for c in wanted if c in names]
        if self.is_v3:
            if "episode_index" not in names:
                raise LeRobotFormatError(f"{path}: no column 'episode_index' to find episode {episode}'s rows")
            table = pq.read_table(path, columns=columns, filters=[("episode_index", "==", episode)])
        else:
            table = pq.read_table(path, columns=columns)
            found = _ints(table, "episode_index", path)
            if found is not None and len(found) and (found != episode).any():
                raise LeRobotFormatError(f"{path}: holds rows of episode(s) {sorted(set(found.tolist()))}, "
                                         f"expected only episode {episode}")
        if not table.num_rows:
            raise LeRobotFormatError(f"{path}: no rows for episode {episode}")
        frame_index = _ints(table, "frame_index", path)
        if frame_index is not None:
            order = np.argsort(frame_index, kind="stable")
            if not np.array_equal(frame_index[order], np.arange(len(order))):
                raise LeRobotFormatError(f"{path}: episode {episode}'s frame_index values are not 0..{len(order) - 1}")
            table = table.take(pa.array(order))
        record = self.records().get(episode)
        if record is not None and record.length is not None and record.length != table.num_rows:
            raise LeRobotFormatError(f"{path}: episode {episode} has {table.num_rows} rows, its metadata says "
                                     f"length {record.length}")
        return table

    def timestamps(self, table: pa.Table, episode: int) -> np.ndarray:
        """Seconds from the episode's start per row (``timestamp``, else ``frame_index / fps``)."""
        if "timestamp" in table.column_names:
            return _matrix(table, "timestamp", self.data_path(episode))[:, 0].astype(np.float64)
        return np.arange(table.num_rows, dtype=np.float64) / self.fps

    def frames(self, episode: int, camera: str | None = None, rows: np.ndarray | None = None,
               size: tuple[int, int] | None = None, fit: str = "stretch", table: pa.Table | None = None) -> np.ndarray:
        """uint8 ``[len(rows), h, w, 3]`` frames of the episode's ``rows`` (all by default) from ``camera``."""
        key = self.camera_key(camera)
        if key in self.image_keys:
            if table is None or key not in table.column_names:
                table = self.table(episode, [key])
            rows = np.arange(table.num_rows) if rows is None else np.asarray(rows, dtype=np.int64)
            return self.images(table, key, rows, episode, size, fit)
        table = table if table is not None else self.table(episode, [])
        times = self.timestamps(table, episode)
        rows = np.arange(len(times)) if rows is None else np.asarray(rows, dtype=np.int64)
        video, start, end = self.video_span(episode, camera)
        if not video.is_file():
            raise LeRobotFormatError(f"episode {episode}: its video {video} does not exist")
        return decode_at(video, start + times[rows], self.fps, start, end, size, fit)

    def images(self, table: pa.Table, key: str, rows: np.ndarray, episode: int, size: tuple[int, int] | None,
               fit: str) -> np.ndarray:
        """The image column ``key`` at ``rows``, decoded with Pillow to RGB (and resized to ``size``)."""
        source = self.data_path(episode)
        if key not in table.column_names:
            raise LeRobotFormatError(f"{source}: no column '{key}' for image feature '{key}'")
        frames = []
        for i, value in zip(rows.tolist(), table.column(key).take(pa.array(rows)).to_pylist()):
            data = value.get("bytes") if isinstance(value, dict) else None
            path = value.get("path") if isinstance(value, dict) else None
            if data is None and path:
                file = self.root / path
                if not file.is_file():
                    raise LeRobotFormatError(f"{source}: row {i} of '{key}' names image {file}, which does not exist")
                data = file.read_bytes()
            if data is None:
                raise LeRobotFormatError(f"{source}: row {i} of '{key}' holds no image ({{bytes, path}} struct "
                                         f"expected, got {type(value).__name__})")
            try:
                with Image.open(io.BytesIO(data)) as image:
                    frames.append(np.asarray(image.convert("RGB")))
            except (OSError, ValueError) as exc:
                raise LeRobotFormatError(f"{source}: row {i} of '{key}' is not a readable image ({exc})") from None
        if len({f.shape for f in frames}) > 1:
            raise LeRobotFormatError(f"{source}: the images of '{key}' differ in size")
        frames = np.stack(frames)
        return frames if size is None else resize_frames(frames, *size, fit)

    def task_of(self, episode: int, table: pa.Table | None = None) -> tuple[str, list[str]]:
        """The episode's instruction and every task it has (see the module docstring)."""
        record = self.records().get(episode, EpisodeRecord(episode))
        tasks = self.tasks()
        indices = _ints(table, "task_index", self.data_path(episode)) if table is not None else None
        from_rows = []
        for i in dict.fromkeys([] if indices is None else indices.tolist()):
            if i in tasks:
                from_rows.append(tasks[i])
            elif not record.tasks:
                raise LeRobotFormatError(f"{self.root}: episode {episode} uses task_index {i}, which the task "
                                         f"table ({TASKS_PARQUET if self.is_v3 else TASKS_JSONL}) lacks")
        every = list(dict.fromkeys([*from_rows, *record.tasks]))
        if indices is not None and len(indices) and int(indices[0]) in tasks:
            return tasks[int(indices[0])], every
        if every:
            return every[0], every
        raise LeRobotFormatError(f"{self.root}: episode {episode} has no task (no task_index column with a task "
                                 "table, and no tasks in the episode metadata)")

    def episode(self, episode: int, camera: str | None = None, step: int = 1, size: tuple[int, int] | None = None,
                fit: str = "stretch", state_key: str = STATE_KEY, action_key: str = ACTION_KEY) -> RawEpisode:
        """Every ``step``-th row of one episode from row 0: frames, raw state and action, task."""
        if step < 1:
            raise ValueError(f"step must be at least 1, got {step}")
        key = self.camera_key(camera)
        image = [key] if key in self.image_keys else []
        table = self.table(episode, [state_key, action_key, *image])
        source = self.data_path(episode)
        rows = np.arange(0, table.num_rows, step)
        states = _matrix(table, state_key, source)[rows]
        actions = _matrix(table, action_key, source)[rows]
        for what, array in ((state_key, states), (action_key, actions)):
            if not np.isfinite(array).all():
                raise LeRobotFormatError(f"{source}: column '{what}' of episode {episode} holds NaN or inf")
        frames = self.frames(episode, camera, rows, size, fit, table)
        task, tasks = self.task_of(episode, table)
        return RawEpisode(episode, rows, frames, states, actions, task, tasks)


def source_to_frame(points: np.ndarray, source: tuple[int, int], size: tuple[int, int], fit: str) -> np.ndarray:
    """Pixel-centre (x, y) ``[..., 2]`` in a ``source`` (h, w) frame -> the same points in the ``size`` (h, w) frame
    that :func:`resize_frames` makes of it with ``fit``."""
    (h, w), (height, width) = source, size
    x, y = points[..., 0].astype(np.float64), points[..., 1].astype(np.float64)
    if fit == "crop" and h * width != w * height:  # the centred region resize_frames keeps
        if w * height > h * width:
            keep = max(1, round(h * width / height))
            x, w = x - (w - keep) // 2, keep
        else:
            keep = max(1, round(w * height / width))
            y, h = y - (h - keep) // 2, keep
    return np.stack([(x + 0.5) * width / w - 0.5, (y + 0.5) * height / h - 0.5], axis=-1)


def interaction_annotations(values: np.ndarray, source: tuple[int, int], size: tuple[int, int], fit: str,
                            where: str) -> list[FrameAnnotation]:
    """Per kept row, the interaction points ``[n, 3 k]`` (module docstring) as a FrameAnnotation at ``size``;
    ``time`` is the row's place among the kept rows (the episode's frame index)."""
    if values.shape[1] == 0 or values.shape[1] % 3:
        raise LeRobotFormatError(f"{where}: an interaction-point feature holds (x, y, visible) per point, so its "
                                 f"width must be a multiple of 3; it is {values.shape[1]}")
    points = values.reshape(len(values), -1, 3)
    visible = (points[..., 2] > 0) & np.isfinite(points[..., :2]).all(-1)
    pixels = source_to_frame(np.nan_to_num(points[..., :2]), source, size, fit)
    height, width = size
    inside = (np.rint(pixels[..., 0]) >= 0) & (np.rint(pixels[..., 0]) < width) & (
        np.rint(pixels[..., 1]) >= 0) & (np.rint(pixels[..., 1]) < height)
    return [FrameAnnotation(time=float(j), points=pixels[j], point_visible=visible[j] & inside[j])
            for j in range(len(points))]


NUMERIC = ("float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8", "bool")


def camera_size(data: LeRobotDataset, key: str) -> tuple[int, int]:
    """(height, width) of a camera feature as info.json declares it (its ``names``, else [H, W, C])."""
    shape, names = data.features[key]["shape"], data.features[key].get("names") or []
    if "height" in names and "width" in names:
        return shape[names.index("height")], shape[names.index("width")]
    return shape[0], shape[1]


def feature_names(data: LeRobotDataset, key: str) -> list[str] | None:
    """The per-dimension names info.json declares for a vector feature (a list, or a mapping with one list, as some
    LeRobot writers give), when there is one name per dimension; else None."""
    names = data.features[key].get("names")
    if isinstance(names, dict) and len(names) == 1:
        names = next(iter(names.values()))
    width = data.features[key]["shape"][0]
    if isinstance(names, list) and all(isinstance(n, str) for n in names) and len(names) == width:
        return names
    return None


def robot_layout(data: LeRobotDataset, cfg: ModelConfig, state_key: str, action_key: str, state: str | None = None,
                 action: str | None = None) -> RobotLayout:
    """The state and action layouts of a build (data/layout.py: ``state``/``action`` specs, default the identity);
    LayoutError with the reason and the options when one does not parse or fit, or when the action is joint space and
    no layout was declared (no declared transform maps joints to the model's end-effector chunk)."""
    parts = {}
    for what, key, spec, dim in (("state", state_key, state, cfg.action.state_dim),
                                 ("action", action_key, action, cfg.action.action_dim)):
        names = feature_names(data, key)
        if what == "action" and spec is None and joint_space(names):
            raise LayoutError(f"the action '{key}' holds joint positions ({', '.join(names)}); no declared transform "
                              f"maps them to the model's {dim}-D end-effector action (that is the robot's forward "
                              "kinematics): choose end-effector features (--action-key, --action), or, for a model "
                              "whose action is this robot's joints, declare it with --action (e.g. --action 0:"
                              f"{min(dim, len(names))})")
        reference = {} if what == "state" else {"reference_dim": data.features[state_key]["shape"][0],
                                                 "reference_names": feature_names(data, state_key)}
        parts[what] = VectorLayout.parse(spec, data.features[key]["shape"][0], dim, names, what=f"{what} '{key}'",
                                         **reference)
    return RobotLayout(**parts)


def check_dataset(data: LeRobotDataset, cfg: ModelConfig, camera: str | None, state_key: str, action_key: str,
                  affordance_key: str | None = None, state: str | None = None, action: str | None = None) -> list[str]:
    """What info.json declares, checked against what a build needs, before any frame or encoder: one line per
    problem (none: the build can run). The version, fps and feature specs were checked when ``data`` opened."""
    problems = []
    try:
        key = data.camera_key(camera)
        if len(data.features[key]["shape"]) != 3:
            problems.append(f"camera '{key}' has shape {data.features[key]['shape']}, not [height, width, channels]")
    except LeRobotFormatError as exc:
        problems.append(str(exc).removeprefix(f"{data.root}: "))
    if not data.episode_indices():
        problems.append("no episodes (total_episodes 0)")
    vectors = True
    for what, name in (("state", state_key), ("action", action_key)):
        spec = data.features.get(name)
        if spec is None:
            problems.append(f"no feature '{name}' for the {what} (--{what}-key; features: {', '.join(data.features)})")
        elif spec["dtype"] not in NUMERIC or len(spec["shape"]) != 1:
            problems.append(f"the {what} feature '{name}' is {spec['dtype']} {spec['shape']}, not a numeric vector")
        else:
            continue
        vectors = False
    if vectors:
        try:
            robot_layout(data, cfg, state_key, action_key, state, action)
        except LayoutError as exc:
            problems.append(f"{exc} (--state / --action; model.action.state_dim / action_dim)")
    if affordance_key is not None:
        spec = data.features.get(affordance_key)
        if spec is None:
            problems.append(f"no feature '{affordance_key}' for the interaction points (features: "
                            f"{', '.join(data.features)})")
        elif spec["dtype"] not in NUMERIC or len(spec["shape"]) != 1 or spec["shape"][0] % 3:
            problems.append(f"the interaction-point feature '{affordance_key}' is {spec['dtype']} {spec['shape']}; "
                            "it needs (x, y, visible) per point: a numeric vector whose length is a multiple of 3")
    return problems


def build_plan(data: LeRobotDataset, cfg: ModelConfig, camera: str | None, fps: float, fit: str, state_key: str,
               action_key: str, affordance_key: str | None, clips_per_episode: int, episodes_per_shard: int,
               state: str | None = None, action: str | None = None) -> list[str]:
    """The lines ``awam-build-lerobot --check`` prints: what a build would read and make, from the metadata."""
    key = data.camera_key(camera)
    step = frame_step(data.fps, fps)
    episodes = len(data.episode_indices())
    h, w = camera_size(data, key)
    lines = [f"LeRobot {data.version} data set {data.root} ({data.robot_type or 'unknown robot'}): {episodes} "
             f"episodes at {data.fps:g} fps",
             f"camera {key} ({data.features[key]['dtype']}, {h} x {w}) -> {cfg.image_height} x {cfg.image_width} "
             f"({fit})",
             f"frames: every {step} row(s) from row 0 -> {data.fps / step:g} fps (asked {fps:g})"]
    layout = robot_layout(data, cfg, state_key, action_key, state, action)
    for what, name, vector in (("state", state_key, layout.state), ("action", action_key, layout.action)):
        names = feature_names(data, name)
        named = f" {names}" if names else ""
        lines.append(f"{what}: {name} [{vector.source_dim}]{named} -> model {what} [{vector.model_dim}], layout "
                     f"'{vector.spec or 'identity'}':")
        lines += [f"  {line}" for line in vector.describe()]
    if affordance_key is None:
        lines.append("affordance: none (clips without afd/heat: has_affordance: false, Stage II)")
    else:
        points = data.features[affordance_key]["shape"][0] // 3
        lines.append(f"affordance: {affordance_key}, {points} interaction point(s) per frame -> afd/heat fields")
    lines.append(f"clips: up to {clips_per_episode} per episode (an episode shorter than one clip after resampling "
                 f"gives none); shards: {-(-episodes // episodes_per_shard)} of up to {episodes_per_shard} episodes")
    return lines


def frame_step(source_fps: float, fps: float) -> int:
    """Rows to advance per kept frame for a target ``fps`` (at least 1; no upsampling)."""
    if not fps > 0:
        raise ValueError(f"target fps must be positive, got {fps}")
    return max(1, int(round(source_fps / fps)))


def episodes(root: str | Path | LeRobotDataset, cfg: ModelConfig, camera: str | None = None, fps: float = 10.0,
             dataset_name: str | None = None, embodiment: str | None = None, *, indices: Iterable[int] | None = None,
             fit: str = "stretch", state_key: str = STATE_KEY, action_key: str = ACTION_KEY,
             affordance_key: str | None = None, state: str | None = None, action: str | None = None
             ) -> Iterator[Episode]:
    """Robot episodes at the model's frame size and ``fps`` (choices in the module docstring).

    ``dataset_name`` (default: the root directory's name) is the data set named in every sample's
    meta and statistics; ``embodiment`` defaults to info.json's ``robot_type`` (else "unknown");
    ``indices`` restricts the episodes read (default: all, in index order); ``affordance_key`` names
    the interaction-point feature that annotates the frames (default: none, clips without afd/heat); ``state`` and
    ``action`` are the layouts of :func:`robot_layout` (data/layout.py).
    """
    data = root if isinstance(root, LeRobotDataset) else LeRobotDataset(root)
    dataset_name = dataset_name or data.root.resolve().name
    embodiment = embodiment or data.robot_type or "unknown"
    key = data.camera_key(camera)
    step = frame_step(data.fps, fps)
    effective = data.fps / step
    if abs(effective - fps) > 0.01 * fps:
        log.warning("%s: source fps %g with a step of %d gives %g fps, not the requested %g", data.root, data.fps,
                    step, effective, fps)
    size = (cfg.image_height, cfg.image_width)
    try:
        layout = robot_layout(data, cfg, state_key, action_key, state, action)
    except LayoutError as exc:
        raise LeRobotFormatError(f"{data.root}: {exc}") from None
    if affordance_key is not None:
        if affordance_key not in data.features:
            raise LeRobotFormatError(f"{data.root}: no feature '{affordance_key}' for the interaction points "
                                     f"(features: {', '.join(data.features)})")
        source = camera_size(data, key)
    for index in (data.episode_indices() if indices is None else indices):
        raw = data.episode(index, key, step, size, fit, state_key, action_key)
        where = f"{data.data_path(index)}"
        annotations = None
        if affordance_key is not None:
            values = _matrix(data.table(index, [affordance_key]), affordance_key, data.data_path(index))[raw.rows]
            annotations = interaction_annotations(values, source, size, fit, f"{where}: '{affordance_key}'")
        meta = {"lerobot_episode": int(index), "source_fps": data.fps, "frame_step": step, "camera": key,
                "layout": layout.to_json(), "state_valid": layout.state.valid, "action_valid": layout.action.valid}
        if len(raw.tasks) > 1:
            meta["tasks"] = raw.tasks
        yield Episode(name=f"{safe_name(dataset_name)}-ep{index:06d}", kind=ROBOT, frames=raw.frames,
                      instruction=raw.task, fps=effective, dataset=dataset_name, embodiment=embodiment,
                      states=layout.state.apply(raw.states), actions=layout.action.apply(raw.actions), meta=meta,
                      annotations=annotations,
                      action_reference=layout.action.reference(raw.states) if layout.action.deltas else None)
