"""From episodes to shard samples: clip windows, affordance targets, filters and frozen-encoder outputs.

Every builder (MetaWorld, LeRobot, human video) produces :class:`Episode` objects (frames at
the model's frame size, optional per-frame states, actions and affordance annotations) and
hands them to :class:`ClipMaker`, which writes nothing itself and returns
``(key, sample)`` pairs in the format of :mod:`awam_dist.data.schema`.

A clip is anchored at its **current frame** c, the last observed one: its
``clip_frames(cfg)`` = 17 frame indices are ``c - 4 .. c + 12`` (P = 5 observed, T = 12
future); indices before the episode's start repeat frame 0, so the very first frame of an
episode can be a current frame, as it is when a policy starts. A window must end inside the
episode. For robot clips the state is the one at c and the action chunk is the actions
taken at frames ``c .. c + 11`` (the action at frame n moves the scene to frame n + 1).

Per clip: the afd fields of the 12 future frames come from
:func:`targets.build_fields` (annotation times are episode frame indices), the two clip
filters run on the whole clip (rejections are counted in ``ClipMaker.counts`` and the clip
is dropped). A clip whose future frames all lack a field (reason ``affordance_empty``: e.g. the
gripper hides the button during a press) has no valid interaction annotation. A human one is
dropped. A robot one is dropped too under ``data.invalid_affordance: filter`` (the default, the
paper's quality control: counted under its reason in the build report); under ``mask`` it is kept
for its actions, its fields empty with ``afd_valid`` all false, exactly as the absent frames of a
partly occluded clip already are (the targets' "no visible support" under occlusion: an empty
field, heat = the RGB frame since R(I, 0) == I), counted as accepted and in
``ClipMaker.affordance_absent`` (and its 12 frames in ``invalid_fields``), and training gives it
no afd, heat or reconstruction loss (``afd_weight`` 0, data/batches.py). ``afd.npy`` stores the
fields as uint8, and ``heat.npy`` is the VAE encoding of
[history RGB frames; R(I_t, F_t) of the future frames] with only the future latent slots
kept (docs/design.md#affordance-targets). An episode without annotations gives clips without afd/heat
(Stage II robot data) and only the camera-shake filter applies. ``meta.json`` adds to the
schema's fields ``episode``, ``current_frame``, ``afd_valid`` (per future frame: has a field)
and whatever the builder put in ``Episode.meta``. With ``keep_frames`` (default: when the
encoders are the tiny random ones, whose decoder shows only noise) the clip's source frames
are stored too, as ``frames.npy`` (uint8 [17, H, W, 3]), for inspection and previews; loaders
ignore that member.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from awam_dist.config import ModelConfig
from awam_dist.data.encoders import FrozenEncoders
from awam_dist.data.sampler import HUMAN, ROBOT
from awam_dist.data.schema import clip_frames
from awam_dist.data.targets import (ACCEPTED, NO_AFFORDANCE, FilterCounts, FilterResult, FrameAnnotation,
                                    TargetConfig, apply_filters, build_fields, camera_shake_filter, render_heatmap)


INVALID_AFFORDANCE = ("filter", "mask")  # data.invalid_affordance: what a robot clip without any field becomes

# the meta.json fields that ClipMaker writes itself; an episode's meta may not redefine them
CLIP_META = {"source", "dataset", "embodiment", "instruction", "fps", "frames", "episode", "current_frame",
             "afd_valid"}


@dataclass
class Episode:
    """One recorded episode at the model's frame size.

    frames [N, H, W, 3] uint8; states [N, d_s] and actions [N, d_A] (robot only; actions[n]
    is taken at frame n); annotations: one per frame with ``time`` = frame index, or None. ``action_reference``
    [N, d_A] (robot, optional): what a clip's chunk is relative to, taken at its current frame (an action layout's
    ``delta`` items, data/layout.py: the state there, openpi's delta actions; 0 in the other dimensions).
    ``name`` is unique within a data set and contains no '.' (it prefixes the sample keys). Human video may be
    annotated on some frames only: its annotations are those frames' (``time`` = frame index), the others are
    filled or flagged by data/targets.py. ``camera_motion`` [N - 1]: the image motion in pixels between
    consecutive frames measured from the camera (data/sources/human.py), for the shake filter; None: estimated from
    the frames.
    """

    name: str
    kind: str
    frames: np.ndarray
    instruction: str
    fps: float
    dataset: str
    embodiment: str
    states: np.ndarray | None = None
    actions: np.ndarray | None = None
    annotations: list[FrameAnnotation] | None = None
    meta: dict = field(default_factory=dict)
    camera_motion: np.ndarray | None = None
    action_reference: np.ndarray | None = None

    def __post_init__(self):
        if self.kind not in (HUMAN, ROBOT):
            raise ValueError(f"episode kind must be {HUMAN} or {ROBOT}, got {self.kind!r}")
        if "." in self.name:
            raise ValueError(f"episode name {self.name!r} must not contain '.'")
        n = len(self.frames)
        if self.kind == ROBOT and (self.states is None or self.actions is None):
            raise ValueError(f"robot episode {self.name} needs states and actions")
        for what, array in (("states", self.states), ("actions", self.actions),
                            ("action references", self.action_reference)):
            if array is not None and len(array) != n:
                raise ValueError(f"episode {self.name}: {len(array)} {what} for {n} frames")
        if self.kind == ROBOT and self.annotations is not None and len(self.annotations) != n:
            raise ValueError(f"episode {self.name}: {len(self.annotations)} annotations for {n} frames")
        taken = set(self.meta) & CLIP_META
        if taken:
            raise ValueError(f"episode {self.name}: meta keys {sorted(taken)} are the clip's own (meta.json)")
        if self.camera_motion is not None and len(self.camera_motion) != max(0, n - 1):
            raise ValueError(f"episode {self.name}: {len(self.camera_motion)} camera motions for {n} frames")


def clip_window(current: int, cfg: ModelConfig) -> list[int]:
    """Episode frame indices of the clip whose last observed frame is ``current`` (clamped at 0)."""
    first = current - (cfg.history_frames - 1)
    return [max(0, first + j) for j in range(clip_frames(cfg))]


def last_current(num_frames: int, cfg: ModelConfig) -> int:
    """The latest current frame whose clip still ends inside an episode of ``num_frames`` frames."""
    return num_frames - (clip_frames(cfg) - cfg.history_frames) - 1


def window_motion(motion: np.ndarray, window: list[int]) -> np.ndarray:
    """The per-pair camera motion along a clip's window of episode frame indices (a repeated frame moves nothing)."""
    cumulative = np.concatenate([[0.0], np.cumsum(np.asarray(motion, dtype=np.float64))])
    return np.array([abs(cumulative[b] - cumulative[a]) for a, b in zip(window[:-1], window[1:], strict=True)])


def spread_currents(num_frames: int, cfg: ModelConfig, clips: int) -> list[int]:
    """``clips`` current frames spread evenly from the episode's first frame to the last usable one."""
    last = last_current(num_frames, cfg)
    if last < 0:
        return []
    return sorted({int(round(v)) for v in np.linspace(0, last, max(1, clips))})


class ClipMaker:
    """Turns episodes into samples with one set of frozen encoders; counts the filters' outcomes."""

    def __init__(self, cfg: ModelConfig, encoders: FrozenEncoders, targets: TargetConfig | None = None,
                 keep_frames: bool | None = None, invalid_affordance: str = "filter"):
        if invalid_affordance not in INVALID_AFFORDANCE:
            raise ValueError(f"invalid_affordance must be one of {', '.join(INVALID_AFFORDANCE)}, "
                             f"got {invalid_affordance!r}")
        self.cfg, self.encoders, self.targets = cfg, encoders, targets or TargetConfig()
        self.keep_invalid = invalid_affordance == "mask"
        self.keep_frames = encoders.random if keep_frames is None else keep_frames
        self.counts = FilterCounts()
        self.invalid_fields = 0  # future frames left without a field (long gaps, occlusion)
        self.affordance_absent = 0  # robot clips kept (mask) although no future frame has a field
        self.shake_from = {"camera": 0, "frames": 0}  # clips whose shake filter read the camera's motion / the frames

    def samples(self, episode: Episode, currents: list[int]) -> list[tuple[str, dict]]:
        cfg, frames = self.cfg, episode.frames
        if frames.shape[1:] != (cfg.image_height, cfg.image_width, 3) or frames.dtype != np.uint8:
            raise ValueError(f"episode {episode.name}: frames must be uint8 [N, {cfg.image_height}, "
                             f"{cfg.image_width}, 3], got {frames.dtype} {list(frames.shape)}")
        P = cfg.history_frames
        kept, videos = [], []
        for c in currents:
            if not 0 <= c <= last_current(len(frames), cfg):
                raise ValueError(f"episode {episode.name}: current frame {c} leaves no complete clip")
            window = clip_window(c, cfg)
            clip = frames[window]
            entry = {"current": c, "window": window}
            motion = None if episode.camera_motion is None else window_motion(episode.camera_motion, window)
            self.shake_from["frames" if motion is None else "camera"] += 1
            if episode.annotations is not None:
                fields = build_fields(episode.annotations, window[P:], cfg.image_height, cfg.image_width,
                                      self.targets)
                result = apply_filters(clip, fields.fields, fields.valid, self.targets, motion=motion)
                if result.reason == NO_AFFORDANCE and episode.kind == ROBOT and self.keep_invalid:
                    result = FilterResult(True, result.value, ACCEPTED)  # kept for its actions, afd absent
                    self.affordance_absent += 1
                if not self.counts.record(result):
                    continue
                entry["fields"], entry["valid"] = fields.fields, fields.valid
                heat_video = np.concatenate([clip[:P], render_heatmap(clip[P:], fields.fields,
                                                                      self.targets.alpha_max)])
                videos.append(heat_video)
            elif not self.counts.record(camera_shake_filter(clip, self.targets, motion)):
                continue
            videos.append(clip)
            kept.append(entry)
        if not kept:
            return []
        latents = iter(self.encoders.encode_video(np.stack(videos)))
        text = self.encoders.encode_text(episode.instruction)
        out = []
        for entry in kept:
            c = entry["current"]
            meta = {"source": episode.kind, "dataset": episode.dataset, "embodiment": episode.embodiment,
                    "instruction": episode.instruction, "fps": float(episode.fps), "frames": entry["window"],
                    "episode": episode.name, "current_frame": c, **episode.meta}
            sample = {"meta": meta, "text": text}
            if "fields" in entry:
                sample["heat"] = next(latents)[:, cfg.history_slots:]
                sample["afd"] = np.rint(entry["fields"] * 255.0).astype(np.uint8)
                meta["afd_valid"] = [bool(v) for v in entry["valid"]]
                self.invalid_fields += int((~entry["valid"]).sum())
            sample["rgb"] = next(latents)
            if self.keep_frames:
                sample["frames"] = frames[entry["window"]]
            if episode.kind == ROBOT:
                sample["state"] = np.asarray(episode.states[c], dtype=np.float32)
                chunk = np.asarray(episode.actions[c:c + cfg.action.chunk], dtype=np.float32)
                if episode.action_reference is not None:
                    chunk = chunk - np.asarray(episode.action_reference[c], dtype=np.float32)
                sample["action"] = chunk
            out.append((f"{episode.name}-c{c:04d}", sample))
        return out
