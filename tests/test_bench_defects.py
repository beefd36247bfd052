"""Defects of issue 13 found on the way to the policy benchmark: a freeze list naming an absent module fails
at config load (and configs/ablations/no_affordance.yaml layers over Stage II), robot clips whose affordance is
hidden are kept for the action loss, and tools/eval_metaworld.py follows the data set's recorded settings."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from awam_dist.config import ConfigError, load_config
from awam_dist.data.batches import collate_host
from awam_dist.data.clips import ClipMaker, Episode
from awam_dist.data.encoders import FrozenEncoders
from awam_dist.data.targets import NO_AFFORDANCE, FrameAnnotation

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))
import eval_metaworld as ev  # noqa: E402

from awam_dist.data.sources.metaworld import RecordSettings  # noqa: E402
from awam_dist.eval.metaworld_loop import find_build, recorded_settings  # noqa: E402

STAGE2_TOY = REPO / "configs" / "stage2_toy.yaml"
NO_AFFORDANCE_LAYER = REPO / "configs" / "ablations" / "no_affordance.yaml"


# ------------------------------------------------------------------ (a) train.freeze checked at config load

def test_no_affordance_layer_loads_over_stage2_and_freezes_the_world_with_its_codec():
    full = load_config(STAGE2_TOY)
    assert full.train.freeze == ["world", "codec"]  # 'world' covers the codec where the model has one
    ablated = load_config([STAGE2_TOY, NO_AFFORDANCE_LAYER])
    assert not ablated.model.streams.afd and ablated.train.freeze == ["world"]
    small = load_config([REPO / "configs" / "stage2_small.yaml", NO_AFFORDANCE_LAYER])
    assert small.train.freeze == ["world"]


@pytest.mark.parametrize("overrides, message", [
    (["train.freeze=[world,codec]", "model.streams.afd=false", "model.streams.heat=false"], "no codec"),
    (["train.freeze=[wrold]"], "not a module"),
    (["train.freeze=[action]", "model.action.enabled=false"], "model.action.enabled is false"),
])
def test_a_freeze_list_naming_an_absent_module_fails_at_load(overrides, message):
    with pytest.raises(ConfigError, match=message):
        load_config(STAGE2_TOY, overrides)


# ------------------------------------------------------------------ (b) robot clips whose affordance is hidden

def _episode(kind: str, cfg) -> Episode:
    n, h, w = 25, cfg.image_height, cfg.image_width
    rng = np.random.default_rng(0)
    frames = np.full((n, h, w, 3), 90, np.uint8)  # a still scene: no camera shake
    frames[:, 8:16, 8:16] = rng.integers(0, 255, (8, 8, 3), dtype=np.uint8)
    # the annotation is visible up to frame 4 (the history), then hidden (the gripper over the button)
    annotations = [FrameAnnotation(time=t, points=np.array([[w / 2, h / 2]]), visible=t <= 4) for t in range(n)]
    robot = kind == "robot"
    return Episode(name=f"press-{kind}", kind=kind, frames=frames, instruction="press the button", fps=20.0,
                   dataset="metaworld", embodiment="sawyer", states=np.zeros((n, 7), np.float32) if robot else None,
                   actions=np.ones((n, 7), np.float32) if robot else None, annotations=annotations)


def test_robot_clips_without_any_field_are_kept_under_mask_and_filtered_by_default():
    """data.invalid_affordance: mask keeps such a robot clip for the action loss (affordance absent, afd_weight 0
    when collated); filter, the paper's quality control and the default, drops and counts it."""
    cfg = load_config(REPO / "configs" / "stage1_toy.yaml")
    assert cfg.data.invalid_affordance == "filter"
    maker = ClipMaker(cfg.model, FrozenEncoders.tiny(cfg.model), invalid_affordance="mask")
    robot = maker.samples(_episode("robot", cfg.model), [4])
    assert len(robot) == 1, "the robot clip must be kept for its actions"
    sample = robot[0][1]
    assert sample["meta"]["afd_valid"] == [False] * 12 and not sample["afd"].any()  # absent: empty fields
    assert sample["action"].shape == (12, 7) and "heat" in sample
    assert maker.affordance_absent == 1 and maker.counts.accepted == 1
    human = maker.samples(_episode("human", cfg.model), [4])
    assert human == [] and maker.counts.rejected == {NO_AFFORDANCE: 1}  # nothing to learn from: still dropped
    collated = collate_host([{k: torch.as_tensor(v) if isinstance(v, np.ndarray) else v
                              for k, v in sample.items()}])
    assert collated["afd_weight"].tolist() == [0.0]

    filtering = ClipMaker(cfg.model, FrozenEncoders.tiny(cfg.model))
    assert filtering.samples(_episode("robot", cfg.model), [4]) == []
    assert filtering.counts.rejected == {NO_AFFORDANCE: 1} and filtering.affordance_absent == 0
    with pytest.raises(ValueError, match="filter, mask"):
        ClipMaker(cfg.model, FrozenEncoders.tiny(cfg.model), invalid_affordance="drop")


# ------------------------------------------------------------------ (c) evaluation follows the data set's recording

def test_eval_reads_the_recorded_steps_per_frame_and_camera(tmp_path):
    data = tmp_path / "data"
    (data / "val" / "robot").mkdir(parents=True)
    (data / "build.json").write_text(json.dumps({"steps_per_frame": 2, "robot_camera": "corner2",
                                                 "model": {"image": [64, 64]}}))
    build = find_build(data / "val" / "robot")
    assert build == data / "build.json"
    settings = recorded_settings(RecordSettings(height=64, width=64), build)
    assert (settings.steps_per_frame, settings.robot_camera) == (2, "corner2")
    with pytest.raises(SystemExit, match="128 x 128"):
        recorded_settings(RecordSettings(height=128, width=128), build)
    args = ev.parse(["--checkpoint", "x", "--data", str(data), "--out", str(tmp_path / "e.json")])
    assert args.data == data


def test_parallel_builder_parts_record_their_settings_without_renaming_each_others_file(tmp_path):
    """The benchmark's builder parts start together and each records build.json (a shared temporary name
    made one part fail with FileNotFoundError)."""
    from concurrent.futures import ThreadPoolExecutor

    from awam_dist.data.build import record_settings

    settings = {"tasks": ["reach-v3"], "steps_per_frame": 5}
    outs = [tmp_path / f"out{i}" for i in range(20)]
    for out in outs:
        out.mkdir()
    with ThreadPoolExecutor(4) as pool:
        list(pool.map(lambda out: record_settings(out, settings), [o for o in outs for _ in range(4)]))
    for out in outs:
        assert json.loads((out / "build.json").read_text()) == settings
        assert [p.name for p in out.iterdir()] == ["build.json"]  # no temporary file left behind
