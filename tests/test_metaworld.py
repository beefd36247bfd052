"""The MetaWorld builder: real simulator episodes into shards, checked against the simulator itself.

A module-scoped build of push-v3 (the gripper meets and occludes the puck, so contact points
and occlusion both occur) is read back, then the episode is replayed from what meta.json
records: actions must be the scripted expert's, the state the observation's, and the
affordance peak must sit on the puck as MuJoCo's own segmentation render shows it.
"""

from __future__ import annotations

import io
import json
import os
import warnings
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "osmesa")

from awam_dist.config import load_config  # noqa: E402
from awam_dist.data.build import SettingsChanged  # noqa: E402
from awam_dist.data.shard_format import iter_shard
from awam_dist.data.shards import SampleStream  # noqa: E402
from awam_dist.data.sources import metaworld as mw  # noqa: E402
from tools import build_metaworld  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
CFG = load_config(REPO / "configs" / "stage1_toy.yaml")
M = CFG.model
ARGS = ["--episodes", "1", "--tasks", "push-v3", "--clips-per-episode", "2", "--seed", "3",
        "--toy", "--val-episodes", "0"]  # --toy: tiny encoders and toy shapes (and its defaults, overridden here)

warnings.filterwarnings("ignore", message="Constant.*too high")


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("mw")
    build_metaworld.main(["--out", str(out), *ARGS])
    return out


def raw_samples(shard: Path) -> list[tuple[str, dict, dict]]:
    """(key, meta, raw arrays) of every sample, decoded without the loader (and without pickle)."""
    out = []
    for _, key, members, error in iter_shard(str(shard)):
        assert error is None
        arrays = {name.split(".")[0]: np.load(io.BytesIO(raw), allow_pickle=False)
                  for name, raw in members.items() if name.endswith(".npy")}
        out.append((key, json.loads(members["meta.json"]), arrays))
    return out


def segmentation_centroid(env, camera: mw.Camera, body: str, renderer) -> tuple[np.ndarray, int]:
    """Centre of the pixels where MuJoCo's segmentation render shows ``body`` (in the builder's orientation)."""
    import mujoco

    body_id = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_BODY, body)
    geoms = [g for g in range(env.model.ngeom) if env.model.geom_bodyid[g] == body_id]
    renderer.enable_segmentation_rendering()
    renderer.update_scene(env.data, camera=camera.name)
    seg = camera.orient(renderer.render().copy())
    renderer.disable_segmentation_rendering()
    mask = np.isin(seg[..., 0], geoms) & (seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM)
    rows, cols = np.nonzero(mask)
    return np.array([cols.mean(), rows.mean()]) if len(rows) else np.full(2, np.nan), len(rows)


def test_layout_shapes_and_ranges(built):
    assert sorted(p.name for p in (built / "robot").iterdir()) == ["push-v3-000000.tar"]
    assert sorted(p.name for p in (built / "human").iterdir()) == ["push-v3-000000.tar"]
    report = json.loads((built / "report.json").read_text())
    assert report["samples"] == {"robot": 2, "human": 2} and report["episodes"] == 2
    stats = json.loads((built / "stats.json").read_text())["datasets"]["metaworld"]
    assert stats["count"] == 2 and len(stats["action"]["mean"]) == 7

    for kind in ("robot", "human"):
        for key, meta, a in raw_samples(built / kind / "push-v3-000000.tar"):
            assert meta["source"] == kind and meta["task"] == "push-v3" and meta["fps"] == 20.0
            assert meta["instruction"] in mw.TASKS["push-v3"].instructions
            assert meta["camera"] == ("corner" if kind == "robot" else "corner3")
            assert a["rgb"].shape == (16, 5, 4, 4) and a["heat"].shape == (16, 3, 4, 4)
            assert a["rgb"].dtype == np.float16 and np.isfinite(a["rgb"]).all() and a["rgb"].std() > 0.01
            assert a["afd"].shape == (12, 64, 64) and a["afd"].dtype == np.uint8
            valid = np.array(meta["afd_valid"])
            assert valid.sum() >= 8, meta  # the puck (or the gripper on it) is seen in most frames
            assert (a["afd"][valid].reshape(valid.sum(), -1).max(1) == 255).all()  # per-frame peak 1
            assert (a["afd"][~valid] == 0).all()
            assert a["text"].shape[1] == 32 and 1 <= a["text"].shape[0] <= M.max_text_tokens
            if kind == "robot":
                assert a["state"].shape == (7,) and a["action"].shape == (12, 7)
                assert np.abs(a["action"]).max() <= 1.0
                assert (a["action"][:, 3:6] == 0).all() and (a["state"][3:6] == 0).all()
            else:
                assert "action" not in a and "state" not in a

    # the loader accepts every sample and normalises the robot ones with the statistics beside the shards
    sources = [{"name": "r", "kind": "robot", "shards": str(built / "robot" / "*.tar")}]
    stream = SampleStream(sources, 0, 1, 0, M, stats=built / "stats.json")
    samples = [next(stream) for _ in range(2)]
    assert stream.bad_samples == 0
    assert all(float(s["afd"].max()) == 1.0 for s in samples)


def test_replay_actions_state_and_affordance_peak(built):
    """Re-simulate the recorded episode: the expert's actions, the observed state, the puck under the peak."""
    import mujoco

    clips = raw_samples(built / "robot" / "push-v3-000000.tar")
    meta = clips[0][1]
    env = mw.make_env("push-v3", meta["benchmark_seed"], meta["variant"])
    policy = mw.scripted_policy("push-v3")
    obs, _ = env.reset(seed=meta["reset_seed"])
    camera = mw.Camera(env.model, env.data, "corner", M.image_height, M.image_width)
    renderer = mujoco.Renderer(env.model, M.image_height, M.image_width)
    by_frame = {}  # frame -> (expert action, state, puck centroid, pixels)
    last = max(c[1]["current_frame"] for c in clips) + M.action.chunk
    for n in range(last + 1):
        action = np.clip(policy.get_action(obs), -1, 1)
        by_frame[n] = (mw.seven_d(action), mw.proprio(obs), *segmentation_centroid(env, camera, "obj", renderer))
        for _ in range(meta["steps_per_frame"]):
            obs, *_ = env.step(action)
    renderer.close()

    checked = 0
    for _, meta, a in clips:
        c = meta["current_frame"]
        np.testing.assert_allclose(a["state"], by_frame[c][1], atol=1e-6)
        expert = np.stack([by_frame[c + k][0] for k in range(M.action.chunk)])
        np.testing.assert_allclose(a["action"], expert, atol=1e-6)
        for t, frame in enumerate(meta["frames"][M.history_frames:]):
            centroid, pixels = by_frame[frame][2:]
            if not meta["afd_valid"][t] or pixels < 3:
                continue
            field = a["afd"][t].astype(np.float32) / 255
            col, row = np.rint(centroid).astype(int)
            near = field[max(0, row - 2):row + 3, max(0, col - 2):col + 3]
            assert near.max() >= 0.9, (frame, centroid, np.unravel_index(field.argmax(), field.shape))
            checked += 1
    assert checked >= 6


@pytest.mark.parametrize("name", ["corner", "corner3", "behindGripper"])  # rotated, rotated, upright
def test_projection_matches_segmentation(name):
    import mujoco

    env = mw.make_env("push-v3", 0, 0)
    env.reset(seed=0)
    camera = mw.Camera(env.model, env.data, name, 128, 128)
    renderer = mujoco.Renderer(env.model, 128, 128)
    centroid, pixels = segmentation_centroid(env, camera, "obj", renderer)
    renderer.close()
    body = env.data.xpos[mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_BODY, "obj")]
    projected, depth = camera.project(body[None])
    assert pixels > 10 and depth[0] > 0
    assert camera.rotated == (name != "behindGripper")
    assert np.linalg.norm(projected[0] - centroid) < 1.0, (projected, centroid)


def test_rerun_skips_finished_units_and_refuses_other_settings(built, tmp_path):
    shard = built / "robot" / "push-v3-000000.tar"
    before = shard.stat().st_mtime_ns, shard.read_bytes()
    build_metaworld.main(["--out", str(built), *ARGS])
    assert shard.stat().st_mtime_ns == before[0]
    with pytest.raises(SettingsChanged, match="episodes"):
        build_metaworld.main(["--out", str(built), *ARGS[:1], "2", *ARGS[2:]])
    # an interrupted unit (shard written, report not) is redone, byte for byte the same
    (built / "reports" / "push-v3-000000.json").unlink()
    build_metaworld.main(["--out", str(built), *ARGS])
    assert shard.stat().st_mtime_ns != before[0] and shard.read_bytes() == before[1]


@pytest.mark.slow
def test_toy_config_trains_on_the_embedded_metaworld_data(toy_data, tmp_path):
    """configs/stage1_toy.yaml as a user runs it: data/toy shards on 2 gloo ranks, validation, previews, W&B."""
    from tests.launch import STAGE1_TOY, launch, metrics

    launch(2, tmp_path, "data.source=shards", "train.steps=3", "checkpoint.every=3", "log.wandb=offline",
           "log.val_every=2", "log.preview_every=3", "log.preview_world_steps=2", config=STAGE1_TOY)
    rows = metrics(tmp_path)
    assert [r["step"] for r in rows] == [1, 2, 3]
    assert all(np.isfinite(r["loss"]) and r["bad_samples"] == 0 for r in rows)
    # step 1, then every 2, and at the checkpoint (step 3), which checkpoints/best scores: both parts of the
    # validation set (data.validation's clips and the training sources' holdout), per source, per kind and in all
    per_source = {f"val/{part}/{source}/{term}" for part, sources in
                  (("fixed", ("metaworld_robot_val", "metaworld_human_val")),
                   ("holdout", ("metaworld_robot", "metaworld_human"))) for source in sources
                  for term in ("loss_rgb", "loss_afd", "loss_heat", "loss_rec", "clips")}
    robot_action = {f"val/{part}/{name}/loss_action" for part, name in
                    (("fixed", "metaworld_robot_val"), ("holdout", "metaworld_robot"), ("fixed", "robot"),
                     ("holdout", "robot"), ("all", "robot"))}
    for r in rows:
        assert per_source | robot_action <= r.keys(), sorted(per_source | robot_action - r.keys())
        assert not any(k.endswith("/loss_action") and "human" in k for k in r) and r["val/bad_samples"] == 0
        fixed, held = r["val/fixed/robot/clips"], r["val/holdout/robot/clips"]
        assert fixed == r["val/fixed/metaworld_robot_val/clips"] and held == r["val/holdout/metaworld_robot/clips"] > 0
        assert r["val/all/robot/loss_action"] == pytest.approx(  # the whole set: the clip-weighted mean of its parts
            (fixed * r["val/fixed/robot/loss_action"] + held * r["val/holdout/robot/loss_action"]) / (fixed + held))
    best = json.loads((tmp_path / "checkpoints" / "best").read_text())
    assert best["checkpoint"] == "step_00000003" and best["metric"] == "val/all/robot/loss_action"
    assert best["value"] == pytest.approx(rows[2]["val/all/robot/loss_action"])
    preview = tmp_path / "previews" / "step_00000003.png"
    assert rows[2]["preview"] == str(preview) and preview.stat().st_size > 0
    assert len(rows[2]["afd_peak_error_px"]) == CFG.model.future_slots
    assert list((tmp_path / "wandb").glob("offline-run-*")), "W&B (offline) wrote no run"
    assert (toy_data / "robot").is_dir() and json.loads((toy_data / "report.json").read_text())["samples"]["robot"] > 0


def test_human_only_tasks_and_episodes_give_no_robot_clips_and_test_episodes_add_sealed_ones(tmp_path):
    """--human-only-tasks / --human-only-episodes: tasks, and further training placements of the others, that only
    human clips cover (the benchmark's human x affordance table); --test-episodes: sealed test clips, added to a
    finished build without changing it."""
    out = tmp_path / "mw"
    args = ["--out", str(out), "--toy", "--episodes", "1", "--val-episodes", "0", "--tasks", "push-v3,reach-v3",
            "--human-only-tasks", "reach-v3", "--human-only-episodes", "1", "--clips-per-episode", "1", "--frames",
            "16"]
    build_metaworld.main(args)
    robot = {meta["episode"]: meta for shard in sorted((out / "robot").glob("*.tar"))
             for _, meta, _ in raw_samples(shard)}
    human = {meta["episode"]: meta for shard in sorted((out / "human").glob("*.tar"))
             for _, meta, _ in raw_samples(shard)}
    assert {m["task"] for m in robot.values()} == {"push-v3"} and len(robot) == 1  # push's first episode only
    assert {(m["task"], m["split"]) for m in human.values()} == {("push-v3", "train"), ("reach-v3", "train")}
    assert len(human) == 4  # push: its robot episode's and one human-only placement; reach: two human-only
    placements = {m["placement"] for m in human.values()}
    assert len(placements) == 4 and len(placements - {m["placement"] for m in robot.values()}) == 3
    with pytest.raises(SystemExit):
        build_metaworld.main(["--out", str(tmp_path / "x"), "--toy", "--tasks", "push-v3", "--human-only-tasks",
                              "push-v3"])

    # sealed test episodes (--test-episodes), added to the finished build: robot clips of test placements under
    # OUT/test/robot, one shard per episode, of the robot tasks only; every other file but report.json stays byte for
    # byte (build.json and stats.json included: not a build setting), and report.json counts them apart
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file() and p.suffix in {".tar",
                                                                                                           ".json"}}
    before_report = json.loads((out / "report.json").read_text())
    build_metaworld.main([*args, "--test-episodes", "2"])
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert {str(p) for p, b in before.items() if after[p] != b} == {"report.json"}
    report = json.loads((out / "report.json").read_text())
    assert {k: v for k, v in report.items() if k != "test"} == before_report
    assert report["test"]["episodes"] == 2 and report["test"]["samples"] == {"robot": 2, "human": 0}
    sealed = [meta for shard in sorted((out / "test" / "robot").glob("*.tar")) for _, meta, _ in raw_samples(shard)]
    assert len(list((out / "test" / "robot").glob("*.tar"))) == 2 and not list(out.glob("test/human/*.tar"))
    assert {(m["task"], m["split"]) for m in sealed} == {("push-v3", "test")}  # reach-v3 is human-only
    assert len({m["placement"] for m in sealed}) == 2 and not {m["placement"] for m in sealed} & (
        placements | {m["placement"] for m in robot.values()})


def test_a_check_prints_the_plan_and_builds_nothing(tmp_path):
    out = tmp_path / "never"
    plan = build_metaworld.main(["--toy", "--out", str(out), "--episodes", "2", "--val-episodes", "1", "--tasks",
                                 "push-v3,reach-v3", "--human-only-tasks", "reach-v3", "--episodes-per-shard", "1",
                                 "--check"])["plan"]
    assert "human clips only for reach-v3 (2 episodes each)" in plan
    assert "1 val-split episodes per task into " + str(out / "val") in plan
    assert plan[-1].startswith(f"6 shards (units) into {out}")  # 2 tasks x 2 training episodes + 2 val units
    assert not out.exists()
