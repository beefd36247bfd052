"""Robot layouts (awam_dist/data/layout.py): selection and conversion of a source's state and action into the model's
vectors, the validity that masks padding in the loss and at the input, the LeRobot builder's --state/--action, and a
policy that answers each robot in its own layout."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from PIL import Image
from scipy.spatial.transform import Rotation

from awam_dist.data.batches import collate
from awam_dist.data.build import BuildRefused
from awam_dist.data.layout import LayoutError, VectorLayout
from awam_dist.data.shards import read_samples
from awam_dist.data.stats import load_stats
from tests.conftest import random_model, toy_config

REPO = Path(__file__).resolve().parents[1]
TOY = REPO / "configs" / "stage1_toy.yaml"
M = toy_config().model
QUAT_STATE = ["x", "y", "z", "qx", "qy", "qz", "qw", "gripper"]
EEF_ACTION = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "grip"]
TWO_ARMS = [f"{arm}_{n}" for arm in ("left", "right") for n in EEF_ACTION]
POINT = "observation.affordance_point"  # (x, y, visible) per frame: the clips get afd/heat (Stage I trains on them)


# ------------------------------------------------------------------------------------------------ the layout itself

def test_selection_conversions_and_their_inverse():
    layout = VectorLayout.parse("x,y,z,euler(qx,qy,qz,qw),gripper(gripper,0.08,0)", 8, 7, QUAT_STATE)
    rotation = Rotation.from_euler("xyz", [[0.3, -0.2, 1.1], [-2.0, 0.4, 0.1]])
    source = np.concatenate([[[1, 2, 3], [4, 5, 6]], rotation.as_quat(), [[0.08], [0.02]]], axis=1)
    model = layout.apply(source)
    np.testing.assert_allclose(model[:, :3], source[:, :3], atol=1e-6)
    np.testing.assert_allclose(model[:, 3:6], rotation.as_euler("xyz"), atol=1e-5)
    np.testing.assert_allclose(model[:, 6], [0.0, 0.75], atol=1e-6)  # 0.08 closed -> 0, 0 open -> 1
    back = layout.invert(model)
    quat = rotation.as_quat()
    quat = np.where(quat[:, 3:] < 0, -quat, quat)  # one code per rotation: w >= 0
    np.testing.assert_allclose(back, np.concatenate([source[:, :3], quat, source[:, 7:]], axis=1), atol=1e-5)
    assert layout.valid == [True] * 7

    quat_layout = VectorLayout.parse("0:3,quat(3,4,5),6", 7, 8)
    euler = np.array([[0, 0, 0, 0.1, 0.2, 0.3, 1.0]])
    np.testing.assert_allclose(quat_layout.apply(euler)[0, 3:7], Rotation.from_euler("xyz", [0.1, 0.2, 0.3]).as_quat(),
                               atol=1e-6)
    np.testing.assert_allclose(quat_layout.invert(quat_layout.apply(euler)), euler, atol=1e-6)

    arm = VectorLayout.parse("0:7", 14, 16, TWO_ARMS)
    assert arm.valid == [True] * 7 + [False] * 9
    two = np.arange(14, dtype=np.float32)[None]
    assert arm.apply(two).tolist() == [[*range(7), *[0] * 9]]
    assert arm.invert(arm.apply(two)).tolist() == [[*range(7), *[0] * 7]]  # the right arm is not the model's
    assert VectorLayout.parse(None, 5, 7).valid == [True] * 5 + [False] * 2
    single = VectorLayout.parse("0:6,gripper(6,0,0.08)", 7, 7)  # docs/data.md: a gripper stored in metres
    assert single.apply(np.array([[1, 2, 3, 4, 5, 6, 0.08], [0, 0, 0, 0, 0, 0, 0.0]]))[:, 6].tolist() == [1.0, 0.0]


ABS_STATE = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]
ABS_ACTION = ["target_x", "target_y", "target_z", "target_roll", "target_pitch", "target_yaw", "grip"]
DELTA = "delta(target_x,x),delta(target_y,y),delta(target_z,z),delta(3:6,3:6),grip"


def test_a_delta_action_is_relative_to_the_state_and_comes_back_absolute():
    layout = VectorLayout.parse(DELTA, 7, 7, ABS_ACTION, what="action", reference_dim=7, reference_names=ABS_STATE)
    assert layout.deltas == [(i, i) for i in range(6)]
    state = np.array([0.5, -0.2, 0.9, 0.1, 0.2, 0.3, 1.0])
    np.testing.assert_allclose(layout.reference(state), [*state[:6], 0.0], atol=1e-6)  # the gripper stays absolute
    targets = np.array([[0.6, -0.1, 0.8, 0.15, 0.2, 0.25, 0.0], [0.7, 0.0, 0.7, 0.2, 0.2, 0.2, 1.0]])
    relative = layout.apply(targets) - layout.reference(state)  # what a clip stores (data/clips.py)
    np.testing.assert_allclose(relative[:, :3], targets[:, :3] - state[:3], atol=1e-6)
    np.testing.assert_allclose(layout.invert(relative, state), targets, atol=1e-6)
    with pytest.raises(LayoutError, match="needs the robot's current state"):
        layout.invert(relative)
    again = VectorLayout.from_json(json.loads(json.dumps(layout.to_json())))  # as stats.json and bundles carry it
    assert again == layout
    assert layout.describe()[0] == "model 0 <- target_x minus x at the clip's current frame (delta)"
    with pytest.raises(LayoutError, match="pairs 3 action dimension"):
        VectorLayout.parse("delta(0:3,0:2)", 7, 7, what="action", reference_dim=7)
    with pytest.raises(LayoutError, match="'w' is neither"):
        VectorLayout.parse("delta(0,w)", 7, 7, what="action", reference_dim=7, reference_names=ABS_STATE)
    with pytest.raises(LayoutError, match="is an action item"):
        VectorLayout.parse("delta(0,0)", 7, 7, what="state")


@pytest.mark.parametrize("spec, source_dim, names, message", [
    (None, 8, QUAT_STATE, r"the source has 8 dimensions \(x, y, z, qx, qy, qz, qw, gripper\), more than the model's 7"),
    ("x,y,z,roll", 8, QUAT_STATE, r"'roll' is neither .* \(names: x, y, z, qx, qy, qz, qw, gripper\)"),
    ("0:9", 8, None, "slice 0:9 is not within the source's 8 dimensions"),
    ("euler(0,1,2)", 8, None, r"euler\(...\) reads 4 source dimensions, got 3"),
    ("gripper(7,1,1)", 8, None, "CLOSED and OPEN must differ"),
    ("spin(0)", 8, None, "unknown conversion 'spin'"),
    ("0,(1", 8, None, "unbalanced"),
    ("0:8", 8, None, "fills 8 model dimensions, more than the model's 7"),
    ("x,y,0", 8, QUAT_STATE, r"reads source dimension\(s\) \[0\] twice"),
])
def test_a_bad_layout_says_why_and_what_to_use(spec, source_dim, names, message):
    with pytest.raises(LayoutError, match=message):
        VectorLayout.parse(spec, source_dim, 7, names, what="state")


# ------------------------------------------------------------------------------------------------ LeRobot builds

def write_dataset(root: Path, state_names: list[str], action_names: list[str], seed: int) -> None:
    """A v2.1 LeRobot data set with one image camera (PNG bytes: no video to encode), 2 episodes of 16 frames at 10 fps,
    whose state and action vectors are named ``state_names`` / ``action_names`` (quaternions where the names say), and
    an interaction-point feature."""
    rng = np.random.default_rng(seed)
    h = w = 32
    n, fps = 16, 10
    image = {"dtype": "image", "shape": [h, w, 3], "names": ["height", "width", "channel"]}
    vector = {"observation.state": state_names, "action": action_names, POINT: ["x", "y", "visible"]}
    features = {"observation.images.top": image,
                **{k: {"dtype": "float32", "shape": [len(v)], "names": v} for k, v in vector.items()},
                **{k: {"dtype": d, "shape": [1], "names": None} for k, d in (
                    ("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                    ("index", "int64"), ("task_index", "int64"))}}
    info = {"codebase_version": "v2.1", "robot_type": "toy", "total_episodes": 2, "total_frames": 2 * n,
            "total_tasks": 1, "total_videos": 0, "chunks_size": 1000, "fps": fps,
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet", "video_path": None,
            "features": features}
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(info))
    (root / "meta" / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": "push the block"}) + "\n")
    struct = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    for e in range(2):
        columns = {}
        for key, names in vector.items():
            values = rng.normal(size=(n, len(names))).astype(np.float32)
            if key == POINT:  # an interaction point near the middle, moving right, always visible
                values = np.stack([12 + np.arange(n) * 0.5, np.full(n, 16.0), np.ones(n)], 1).astype(np.float32)
            for i in [i for i, name in enumerate(names) if name.endswith("qx")]:  # unit quaternions
                values[:, i:i + 4] = Rotation.random(n, random_state=seed + e).as_quat()
            columns[key] = pa.array(list(values), type=pa.list_(pa.float32(), len(names)))
        cells = []
        still = rng.integers(0, 255, size=(h, w, 3), dtype=np.uint8)  # a still camera: no shake to filter
        for f in [still] * n:
            buffer = io.BytesIO()
            Image.fromarray(f).save(buffer, format="PNG")
            cells.append({"bytes": buffer.getvalue(), "path": None})
        table = pa.table({**columns, "timestamp": pa.array(np.arange(n, dtype=np.float32) / fps),
                          "frame_index": pa.array(np.arange(n)), "episode_index": pa.array(np.full(n, e)),
                          "index": pa.array(e * n + np.arange(n)), "task_index": pa.array(np.zeros(n, np.int64)),
                          "observation.images.top": pa.array(cells, type=struct)})
        path = root / f"data/chunk-000/episode_{e:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)


def build(root: Path, out: Path, *layout: str) -> dict:
    from tools.build_lerobot import main

    return main(["--toy", "--root", str(root), "--out", str(out), "--config", str(TOY), "--fps", "10",
                 "--clips-per-episode", "2", "--affordance", POINT, *layout])


@pytest.fixture(scope="module")
def two_embodiments(tmp_path_factory) -> dict:
    """An 8-D-state single arm with a quaternion and a two-arm set (14-D state and action) mapped to its left arm,
    built into one data directory each."""
    base = tmp_path_factory.mktemp("layouts")
    write_dataset(base / "quat_arm", QUAT_STATE, EEF_ACTION, seed=1)
    write_dataset(base / "two_arms", TWO_ARMS, TWO_ARMS, seed=2)
    build(base / "quat_arm", base / "out_quat", "--state", "x,y,z,euler(qx,qy,qz,qw),gripper(gripper,-1,1)")
    build(base / "two_arms", base / "out_two", "--state", "0:7", "--action", "left_dx,left_dy,left_dz,4:6,left_grip")
    return {"base": base, "quat": base / "out_quat", "two": base / "out_two"}


def test_the_builder_stores_the_mapped_vectors_and_the_layout(two_embodiments):
    quat = two_embodiments["quat"]
    table = pq.read_table(two_embodiments["base"] / "quat_arm" / "data/chunk-000/episode_000000.parquet")
    raw = np.asarray(table.column("observation.state").to_pylist(), dtype=np.float64)
    samples = read_samples([{"name": "q", "kind": "robot", "shards": str(quat / "robot" / "*.tar")}], "robot", M, 1,
                           affordance_optional=True)
    first = samples[0]  # episode 0's first clip: its current frame is row 0
    expected = np.concatenate([raw[0, :3], Rotation.from_quat(raw[0, 3:7]).as_euler("xyz"), [(raw[0, 7] + 1) / 2]])
    np.testing.assert_allclose(first["state"].numpy(), expected, atol=1e-5)
    assert first["meta"]["state_valid"] == [True] * 7 and first["meta"]["layout"]["state"]["spec"].startswith("x,y,z")
    stats = load_stats(quat / "stats.json")
    assert stats["quat_arm"]["layout"] == first["meta"]["layout"]

    two = read_samples([{"name": "t", "kind": "robot", "shards": str(two_embodiments["two"] / "robot" / "*.tar")}],
                       "robot", M, 1, affordance_optional=True)[0]
    assert two["meta"]["action_valid"] == [True] * 6 + [False]  # the action layout fills 6 of the model's 7
    assert torch.all(two["action"][:, 6] == 0)


def test_a_check_prints_the_mapping_and_refusals_name_the_options(two_embodiments, tmp_path, capsys):
    plan = build(two_embodiments["base"] / "quat_arm", tmp_path / "never", "--check", "--state",
                 "x,y,z,euler(qx,qy,qz,qw),gripper(gripper,-1,1)")["plan"]
    assert "  model 3-5 <- qx, qy, qz, qw (quaternion x,y,z,w -> Euler xyz)" in plan
    assert "  model 6 <- gripper (gripper: -1 closed -> 0, 1 open -> 1)" in plan
    assert not (tmp_path / "never").exists()

    with pytest.raises(BuildRefused) as refused:  # 8-D state, no layout: refused before any work, with the names
        build(two_embodiments["base"] / "quat_arm", tmp_path / "wide")
    assert any("the source has 8 dimensions (x, y, z, qx, qy, qz, qw, gripper)" in p for p in refused.value.problems)

    joints = tmp_path / "joints"
    write_dataset(joints, [f"joint_{i}" for i in range(7)], [f"joint_{i}" for i in range(7)], seed=3)
    with pytest.raises(BuildRefused) as refused:
        build(joints, tmp_path / "joint_out")
    (problem,) = refused.value.problems
    assert "holds joint positions" in problem and "forward kinematics" in problem and "--action" in problem
    assert not (tmp_path / "joint_out").exists()


@pytest.fixture(scope="module")
def absolute_arm(tmp_path_factory) -> Path:
    """A single arm whose actions are absolute end-effector targets, built with delta actions (its output folder)."""
    base = tmp_path_factory.mktemp("absolute")
    write_dataset(base / "abs_arm", ABS_STATE, ABS_ACTION, seed=4)
    build(base / "abs_arm", base / "out", "--action", DELTA)
    return base


def test_absolute_end_effector_targets_are_stored_relative_to_each_clip_s_state(absolute_arm):
    """openpi's delta actions at build time: every step of a clip's chunk minus the state at its current frame; the
    gripper, not in a delta, stays as recorded."""
    tmp_path = absolute_arm
    table = pq.read_table(tmp_path / "abs_arm" / "data/chunk-000/episode_000000.parquet")
    states = np.asarray(table.column("observation.state").to_pylist(), dtype=np.float64)
    actions = np.asarray(table.column("action").to_pylist(), dtype=np.float64)
    samples = read_samples([{"name": "a", "kind": "robot", "shards": str(tmp_path / "out" / "robot" / "*.tar")}],
                           "robot", M, 4, affordance_optional=True)
    checked = 0
    for sample in samples:
        if sample["meta"]["lerobot_episode"] != 0:
            continue
        c, chunk = sample["meta"]["current_frame"], sample["action"].numpy()
        expected = actions[c:c + M.action.chunk].copy()
        expected[:, :6] -= states[c, :6]
        np.testing.assert_allclose(chunk[:len(expected)], expected, atol=1e-5)
        checked += 1
    assert checked >= 1
    assert load_stats(tmp_path / "out" / "stats.json")["abs_arm"]["layout"]["action"]["reference_names"] == ABS_STATE


# ------------------------------------------------------------------------------------------------ training

def test_padded_action_dimensions_train_nothing(two_embodiments):
    """A micro-batch mixing both embodiments carries each clip's validity; where every clip pads an action dimension,
    the loss sends no gradient into the Action Expert's output for it, and the filled ones train."""
    def clips(key: str, name: str, count: int) -> list[dict]:
        shards = [{"name": name, "kind": "robot", "shards": str(two_embodiments[key] / "robot" / "*.tar")}]
        return read_samples(shards, "robot", M, count, str(two_embodiments[key] / "stats.json"),
                            affordance_optional=True)

    mixed = collate(clips("quat", "quat_arm", 1) + clips("two", "two_arms", 1), "cpu")
    assert mixed["action_valid"].tolist() == [[1.0] * 7, [1.0] * 6 + [0.0]]

    two_arms = collate(clips("two", "two_arms", 2), "cpu")
    model = random_model()
    noise = model.draw_noise(2, torch.Generator().manual_seed(0))
    out = model(two_arms, objective="adaptation", noise=noise)
    out["loss_action"].backward()
    head = model.action.head.head
    assert torch.all(head.weight.grad[6] == 0) and head.bias.grad[6] == 0
    assert torch.all(head.weight.grad[:6].abs().sum(1) > 0)

    model.zero_grad()
    unmasked = {k: v for k, v in two_arms.items() if k != "action_valid"}  # the same clips without their layout
    model(unmasked, objective="adaptation", noise=noise)["loss_action"].backward()
    assert head.bias.grad[6] != 0  # without the mask the padding would train


def test_padded_state_dimensions_are_zero_at_the_input(tmp_path):
    from awam_dist.data.stats import Normalizer

    stats = {"d": {"action": {"mean": [0.0] * 7, "std": [1.0] * 7}, "state": {"mean": [1.0] * 7, "std": [2.0] * 7}}}
    sample = {"meta": {"dataset": "d", "state_valid": [True] * 5 + [False] * 2}, "state": torch.full((7,), 3.0)}
    assert Normalizer(stats, M)(sample)["state"].tolist() == [1.0] * 5 + [0.0] * 2


# ------------------------------------------------------------------------------------------------ serving

def test_one_model_serves_each_robot_in_its_own_layout(two_embodiments):
    from awam_dist.data.encoders import FrozenEncoders
    from awam_dist.infer.policy import Policy

    cfg = toy_config("sampler.world_steps=2", "sampler.action_steps=2", "sampler.refine_steps=1")
    model = random_model()
    stats = {**load_stats(two_embodiments["quat"] / "stats.json"), **load_stats(two_embodiments["two"] / "stats.json")}
    encoders = FrozenEncoders.load(two_embodiments["quat"] / "encoders", cfg.model)
    frames = np.zeros((M.history_frames, M.image_height, M.image_width, 3), np.uint8)

    quat = Policy(model, cfg, encoders, stats, "quat_arm")
    state = np.array([0.1, 0.2, 0.3, *Rotation.from_euler("xyz", [0.1, 0.2, 0.3]).as_quat(), 0.5], np.float32)
    assert quat.metadata()["state_dim"] == 8 and quat.metadata()["action_shape"] == [12, 7]
    assert quat.act(frames, "push the block", state).shape == (12, 7)
    with pytest.raises(ValueError, match=r"state must be .* shape \[8\]"):
        quat.act(frames, "push the block", state[:7])

    two = Policy(model, cfg, encoders, stats, "two_arms")
    assert two.metadata()["state_dim"] == 14 and two.metadata()["action_shape"] == [12, 14]
    actions = two.act(frames, "push the block", np.ones(14, np.float32))
    assert actions.shape == (12, 14) and np.all(actions[:, 7:] == 0)  # the right arm is not the model's
    assert np.all(actions[:, 3] == 0)  # left_droll: the action layout reads no roll
    # the filled dimensions come back de-normalised with the two-arm set's own statistics, in its own order
    chunk = two.generate(frames, "push the block", np.ones(14, np.float32)).action[0]
    expected = two.action_scale(chunk).numpy()
    np.testing.assert_allclose(actions[:, [0, 1, 2, 4, 5, 6]], expected[:, :6], atol=1e-5)


def test_a_delta_trained_policy_answers_absolute_targets(absolute_arm):
    """The served chunk of a delta layout is the model's (de-normalised) chunk plus the state the robot sent."""
    from awam_dist.data.encoders import FrozenEncoders
    from awam_dist.infer.policy import Policy

    cfg = toy_config("sampler.world_steps=2", "sampler.action_steps=2", "sampler.refine_steps=1")
    out = absolute_arm / "out"
    encoders = FrozenEncoders.load(out / "encoders", cfg.model)
    policy = Policy(random_model(), cfg, encoders, load_stats(out / "stats.json"), "abs_arm")
    frames = np.zeros((M.history_frames, M.image_height, M.image_width, 3), np.uint8)
    state = np.array([0.5, -0.2, 0.9, 0.1, 0.2, 0.3, 1.0], np.float32)
    actions = policy.act(frames, "push the block", state)
    relative = policy.action_scale(policy.generate(frames, "push the block", state).action[0]).numpy()
    np.testing.assert_allclose(actions[:, :6], relative[:, :6] + state[:6], atol=1e-5)
    np.testing.assert_allclose(actions[:, 6], relative[:, 6], atol=1e-5)
    assert "minus x at the clip's current frame (delta)" in policy.metadata()["layout"]["action"][0]


# ------------------------------------------------------------------------------------------------ a mixed run

@pytest.mark.slow
def test_a_toy_run_mixes_two_embodiments_and_its_bundle_serves_each_in_its_own_layout(two_embodiments, toy_data,
                                                                                     tmp_path):
    from tests.launch import STAGE1_TOY, launch
    from tools.export import export_bundle

    from awam_dist.infer.policy import load_policy

    stats = [str(two_embodiments[k] / "stats.json") for k in ("quat", "two")]
    sources = [{"name": "quat_arm", "kind": "robot", "shards": [str(two_embodiments["quat"] / "robot" / "*.tar")]},
               {"name": "two_arms", "kind": "robot", "shards": [str(two_embodiments["two"] / "robot" / "*.tar")]},
               {"name": "metaworld_human", "kind": "human", "shards": [str(toy_data / "human" / "*.tar")]}]
    layer = tmp_path / "mixed.yaml"
    layer.write_text(json.dumps({"data": {"sources": sources, "validation": [], "holdout": 0.0, "stats": stats}}))
    run = tmp_path / "run"
    launch(1, run, "data.source=shards", "train.steps=4", "schedule.calibration_steps=1",
           "schedule.world_warmup_steps=1", "schedule.lambda_action.steps=1", "checkpoint.every=4", "log.val_every=0",
           "log.preview_every=0", config=(STAGE1_TOY, layer))
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert any(r.get("loss_action") is not None for r in rows)  # the Action phase ran on both robot sources

    # each source normalised with its own statistics: over a data set's clips, its filled dimensions have mean 0
    for key, name in (("quat", "quat_arm"), ("two", "two_arms")):
        spec = [s for s in sources if s["name"] == name]
        clips = read_samples(spec, "robot", M, 100, stats)
        actions = torch.stack([c["action"] for c in clips]).flatten(0, 1)
        filled = torch.tensor(clips[0]["meta"]["action_valid"])
        np.testing.assert_allclose(actions[:, filled].mean(0).numpy(), 0.0, atol=1e-4)
        assert torch.all(actions[:, ~filled] == 0)

    bundle = export_bundle(run, tmp_path / "bundle", dtype="fp32")
    frames = np.zeros((M.history_frames, M.image_height, M.image_width, 3), np.uint8)
    quat = load_policy(bundle, dataset="quat_arm")
    state = np.array([0.1, 0.2, 0.3, *Rotation.from_euler("xyz", [0.1, 0.2, 0.3]).as_quat(), 0.5], np.float32)
    assert quat.metadata()["state_dim"] == 8 and quat.act(frames, "push the block", state).shape == (12, 7)
    two = load_policy(bundle, dataset="two_arms")
    assert two.metadata()["state_dim"] == 14 and two.metadata()["action_shape"] == [12, 14]
    actions = two.act(frames, "push the block", np.ones(14, np.float32))
    assert actions.shape == (12, 14) and np.all(actions[:, 7:] == 0) and np.all(actions[:, 3] == 0)
    assert np.all(actions[:, [0, 1, 2, 4, 5, 6]] != 0)


def test_a_run_config_can_state_each_source_s_layout(two_embodiments, tmp_path):
    """data.sources[].layout: what the builder applies to the source of that name when --state/--action are not
    given (so one run config states every source's layout); a layout on a human source or with other keys is
    refused at config load."""
    from awam_dist.config import ConfigError, load_config

    layer = tmp_path / "run.yaml"
    source = {"name": "two_arms", "kind": "robot", "shards": ["unused/*.tar"],
              "layout": {"state": "0:7", "action": "left_dx,left_dy,left_dz,4:6,left_grip"}}
    layer.write_text(json.dumps({"defaults": [str(TOY)], "data": {"sources": [source], "robot_fraction": 1.0}}))
    from tools.build_lerobot import main

    main(["--toy", "--root", str(two_embodiments["base"] / "two_arms"), "--out", str(tmp_path / "out"), "--config",
          str(layer), "--fps", "10", "--clips-per-episode", "1", "--affordance", POINT])
    stats = load_stats(tmp_path / "out" / "stats.json")
    assert stats["two_arms"]["layout"]["action"]["spec"] == source["layout"]["action"]
    assert stats["two_arms"]["layout"]["state"]["spec"] == "0:7"
    plan = main(["--toy", "--root", str(two_embodiments["base"] / "two_arms"), "--out", str(tmp_path / "never"),
                 "--config", str(layer), "--affordance", POINT, "--action", "0:7", "--check"])["plan"]
    assert any("layout '0:7'" in line and line.startswith("action:") for line in plan)  # the command line wins

    bad = dict(source, layout={"gripper": "6"})
    layer.write_text(json.dumps({"defaults": [str(TOY)], "data": {"sources": [bad], "robot_fraction": 1.0}}))
    with pytest.raises(ConfigError, match="layout takes the keys state and action"):
        load_config(layer)
