"""Policy bundles: sharded weights, the manifest's checks, encoders named by checksum, data sets chosen by name,
and a bundle served from another directory after the run and the data are deleted."""

from __future__ import annotations

import json
import re
import select
import shutil
import subprocess
import sys
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch

from awam_dist.config import load_config, to_yaml
from awam_dist.data.encoders import FrozenEncoders
from awam_dist.data.stats import StatsError
from awam_dist.infer import bundle as bundles
from awam_dist.infer.policy import load_policy
from awam_dist.infer.sampler import SamplerConfig
from awam_dist.model.awam import AffordanceWAM
from tests.launch import STAGE1_TOY

REPO = Path(__file__).resolve().parents[1]
FAST = SamplerConfig(world_steps=2, action_steps=2, refine_steps=2)


def two_datasets(state_dim: int, action_dim: int) -> dict:
    def entry(mean: float, std: float) -> dict:
        return {"action": {"mean": [mean] * action_dim, "std": [std] * action_dim},
                "state": {"mean": [0.0] * state_dim, "std": [1.0] * state_dim}}

    return {"lab_arm": entry(0.0, 1.0), "sim_arm": entry(5.0, 2.0)}


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    """A toy config, a random model's weights and saved tiny random encoders."""
    cfg = load_config(STAGE1_TOY)
    torch.manual_seed(0)
    state = {k: v.clone() for k, v in AffordanceWAM(cfg.model).state_dict().items()}
    encoders = tmp_path_factory.mktemp("encoders") / "encoders"
    FrozenEncoders.tiny(cfg.model).save(encoders)
    return cfg, state, encoders


def write(out: Path, parts, **options) -> Path:
    cfg, state, encoders = parts
    return bundles.write_bundle(out, config_yaml=to_yaml(cfg), state=state,
                                stats=two_datasets(cfg.model.action.state_dim, cfg.model.action.action_dim),
                                sampler=FAST, encoders=options.pop("encoders", encoders), card="# card\n",
                                source={"checkpoint": "ckpt", "step": 7}, control_hz={"sim_arm": 20.0}, **options)


def test_weights_shard_above_the_limit_and_load_back_exactly(tmp_path):
    state = {f"layer{i}.weight": torch.randn(64, 64) for i in range(10)} | {"big": torch.randn(100, 100)}
    one = tmp_path / "one"
    one.mkdir()
    assert bundles.save_weights(state, one, 10**9) == [bundles.WEIGHTS]
    sharded = tmp_path / "sharded"
    sharded.mkdir()
    files = bundles.save_weights(state, sharded, 3 * 64 * 64 * 4)  # 3 layers per shard; "big" alone
    assert files[-1] == bundles.INDEX and len(files) == 6  # 5 shards + index
    index = json.loads((sharded / bundles.INDEX).read_text())
    assert index["metadata"]["total_size"] == sum(t.numel() * 4 for t in state.values())
    assert set(index["weight_map"]) == set(state)
    for directory in (one, sharded):
        loaded = bundles.load_weights(directory)
        assert loaded.keys() == state.keys() and all(torch.equal(loaded[k], state[k]) for k in state)
    index["weight_map"]["ghost"] = files[0]
    (sharded / bundles.INDEX).write_text(json.dumps(index))
    with pytest.raises(bundles.BundleError, match="lack tensors their index names.*ghost"):
        bundles.load_weights(sharded)
    with pytest.raises(bundles.BundleError, match="neither"):
        bundles.load_weights(tmp_path)


def test_a_bundle_is_checked_file_by_file(tmp_path, parts):
    out = write(tmp_path / "bundle", parts, max_shard_bytes=200_000)
    manifest = json.loads((out / bundles.MANIFEST).read_text())
    assert len(manifest["weights"]) > 2 and manifest["datasets"] == ["lab_arm", "sim_arm"]
    assert all(c["copied"] for c in manifest["encoders"]["components"].values()) and manifest["encoders"]["random"]
    assert not list(tmp_path.glob(".bundle.partial-*"))
    bundles.verify(out)
    bundle = bundles.Bundle.open(out)
    assert bundle.sampler() == FAST and sorted(bundle.stats()) == ["lab_arm", "sim_arm"]
    with pytest.raises(bundles.BundleError, match="not an empty directory"):
        write(out, parts)
    assert json.loads((out / bundles.MANIFEST).read_text()) == manifest  # the refused export changed nothing

    shard = out / manifest["weights"][0]
    data = bytearray(shard.read_bytes())
    data[-1] ^= 0xFF  # same size, different content: only the hash sees it
    shard.write_bytes(bytes(data))
    bundles.Bundle.open(out, verify=False)
    with pytest.raises(bundles.BundleError, match=re.escape(shard.name) + ".*SHA-256"):
        bundles.verify(out)
    with pytest.raises(bundles.BundleError, match=re.escape(shard.name) + ".*SHA-256"):
        bundles.Bundle.open(out)  # what a policy loads
    shard.write_bytes(bytes(data[:-10]))
    with pytest.raises(bundles.BundleError, match=re.escape(shard.name) + " has"):
        bundles.Bundle.open(out)
    shard.write_bytes(bytes(data[:-1]) + bytes([data[-1] ^ 0xFF]))  # the original again
    bundles.verify(out)
    (out / bundles.STATS).unlink()
    with pytest.raises(bundles.BundleError, match="stats.json is missing"):
        bundles.Bundle.open(out)
    with pytest.raises(bundles.BundleError, match="not readable"):
        bundles.Bundle.open(tmp_path)


def test_large_encoders_are_named_by_checksum_and_found_elsewhere(tmp_path, parts):
    cfg, _, encoders = parts
    moved = tmp_path / "encoders_at_export"
    shutil.copytree(encoders, moved)
    out = write(tmp_path / "bundle", parts, encoders=moved, copy_encoders_below=50_000)
    components = json.loads((out / bundles.MANIFEST).read_text())["encoders"]["components"]
    assert {name: c["copied"] for name, c in components.items()} == {"vae": False, "text_encoder": False,
                                                                     "tokenizer": True}
    assert not (out / "encoders" / "vae").exists() and (out / "encoders" / "tokenizer").is_dir()
    assert components["vae"]["source"] == str(moved.resolve() / "vae")
    assert bundles.Bundle.open(out).encoder_paths()["vae"] == moved.resolve() / "vae"  # where it was exported from

    robot_machine = tmp_path / "robot_machine"
    moved.rename(robot_machine)
    with pytest.raises(bundles.BundleError, match="encoder 'vae'.*pass --encoders"):
        load_policy(out, sampler=FAST)
    paths = bundles.Bundle.open(out).encoder_paths(robot_machine)
    assert paths == {"vae": robot_machine / "vae", "text_encoder": robot_machine / "text_encoder",
                     "tokenizer": out / "encoders" / "tokenizer"}
    weights = robot_machine / "vae" / "diffusion_pytorch_model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(bundles.BundleError, match="diffusion_pytorch_model.safetensors does not have the SHA-256"):
        load_policy(out, encoders=robot_machine, sampler=FAST)


def test_the_data_set_is_chosen_by_name(tmp_path, parts):
    cfg, _, _ = parts
    out = write(tmp_path / "bundle", parts)
    with pytest.raises(StatsError, match=r"2 data sets \(lab_arm, sim_arm\).*--dataset"):
        load_policy(out)
    with pytest.raises(StatsError, match="no normalisation statistics for data set 'real_arm'.*lab_arm, sim_arm"):
        load_policy(out, dataset="real_arm")
    m = cfg.model
    frames = np.random.default_rng(0).integers(0, 256, (m.history_frames, m.image_height, m.image_width, 3),
                                               dtype=np.uint8)
    state = np.zeros(m.action.state_dim, np.float32)
    lab, sim = (load_policy(out, dataset=name) for name in ("lab_arm", "sim_arm"))
    assert lab.sampler == FAST  # the bundle's sampler defaults
    a, b = lab.act(frames, "reach", state, seed=1), sim.act(frames, "reach", state, seed=1)
    np.testing.assert_allclose(b, 5.0 + 2.0 * a, rtol=1e-5, atol=1e-5)  # sim_arm's units: mean 5, std 2
    meta = sim.metadata()
    assert meta["dataset"] == "sim_arm" and meta["datasets"] == ["lab_arm", "sim_arm"]
    assert meta["control_hz"] == 20.0 and lab.metadata()["control_hz"] is None
    assert meta["model"]["step"] == 7 and meta["model"]["source"] == "ckpt"


@pytest.mark.slow
def test_serve_policy_names_the_data_sets_to_choose_from(tmp_path, parts):
    out = write(tmp_path / "bundle", parts)
    served = subprocess.run([sys.executable, str(REPO / "tools" / "serve_policy.py"), "--checkpoint", str(out),
                             "--port", "0"], capture_output=True, text=True, timeout=300)
    assert served.returncode == 2 and "lab_arm, sim_arm" in served.stderr and "--dataset" in served.stderr
    assert "Traceback" not in served.stderr


@pytest.mark.slow
def test_serve_policy_refuses_a_damaged_bundle_at_start_up(tmp_path, parts):
    out = write(tmp_path / "bundle", parts)
    weights = out / bundles.WEIGHTS
    data = bytearray(weights.read_bytes())
    data[len(data) // 2] ^= 0x01  # one bit in the weights, the size unchanged
    weights.write_bytes(bytes(data))
    served = subprocess.run([sys.executable, str(REPO / "tools" / "serve_policy.py"), "--checkpoint", str(out),
                             "--dataset", "lab_arm", "--port", "0"], capture_output=True, text=True, timeout=300)
    assert served.returncode == 2 and f"{weights} does not have the SHA-256" in served.stderr
    assert "Traceback" not in served.stderr and "serving" not in served.stdout


def _serve(bundle: Path, cwd: Path) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen([sys.executable, str(REPO / "tools" / "serve_policy.py"), "--checkpoint", str(bundle),
                             "--port", "0"], cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert select.select([proc.stdout], [], [], 120)[0], "the server printed no URL within 120 s"
    line = proc.stdout.readline()
    url = re.search(r"ws://127\.0\.0\.1:\d+", line)
    if url is None:
        proc.kill()
        raise AssertionError(line + proc.stderr.read())
    return proc, url.group(0)


@pytest.mark.slow
def test_a_bundle_serves_from_another_directory_with_the_run_and_the_data_gone(toy_run, toy_data, tmp_path):
    from awam_dist.infer.client import PolicyClient

    # The training machine: a copy of the run and of the data, read from its own working directory.
    training = tmp_path / "training"
    shutil.copytree(toy_run, training / "run")
    shutil.copytree(toy_data, training / "data" / "toy")
    bundle = tmp_path / "bundle"
    subprocess.run([sys.executable, str(REPO / "tools" / "export.py"), "--checkpoint", str(training / "run"),
                    "--bundle", str(bundle), "--dtype", "fp32", "--max-shard-size", "300kB", "--world-steps", "2",
                    "--action-steps", "2", "--refine-steps", "2"], cwd=training, check=True)
    reference = load_policy(toy_run, sampler=FAST)
    cfg = reference.cfg
    frames = np.random.default_rng(1).integers(0, 256, (5, cfg.model.image_height, cfg.model.image_width, 3),
                                               dtype=np.uint8)
    state = np.linspace(-0.5, 0.5, 7).astype(np.float32)
    expected = reference.act(frames, "push the puck", state, seed=2)
    shutil.rmtree(training)
    card = (bundle / "README.md").read_text()
    assert "step 2 of" in card and "metaworld 20 Hz" in card and str(training / "run") in card

    robot = tmp_path / "robot"
    robot.mkdir()
    proc, url = _serve(bundle, robot)
    try:
        with PolicyClient(url, timeout=60) as client:
            meta = client.metadata
            assert meta["frames_shape"] == [5, cfg.model.image_height, cfg.model.image_width, 3]
            assert (meta["state_dim"], meta["action_shape"], meta["control_hz"]) == (7, [12, 7], 20.0)
            assert meta["dataset"] == "metaworld" and meta["model"]["step"] == 2
            assert meta["sampler"]["world_steps"] == 2 and meta["sampler"]["refine_steps"] == 2
            actions = client.act(frames, "push the puck", state, seed=2)
        np.testing.assert_allclose(actions, expected, atol=1e-5)
        port = url.rsplit(":", 1)[1]
        direct = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # loopback, whatever *_proxy says
        with direct.open(f"http://127.0.0.1:{port}/healthz", timeout=10) as answer:
            assert answer.status == 200 and answer.read() == b"OK\n"
    finally:
        proc.terminate()
        assert proc.wait(20) == 0, proc.stderr.read()
        proc.stdout.close()
        proc.stderr.close()


def test_the_model_card_reports_the_metrics_at_the_checkpoints_step(tmp_path):
    from tools.export import metrics_at, model_card, parse_size

    rows = [{"step": 1, "loss": 2.0},
            {"step": 2, "loss": 1.5, "val/all/robot/loss_rgb": 0.75, "val/all/robot/loss_action": 0.5},
            {"step": 3, "loss": 1.25, "loss_action": 0.4}, {"step": 5, "loss": 1.0, "val/all/robot/loss_rgb": 0.25}]
    lines = [json.dumps(r) for r in rows]
    (tmp_path / "metrics.jsonl").write_text("\n".join(lines[:3] + ['{"step": 4, "lo'] + lines[3:]) + "\n")
    train, validation = metrics_at(tmp_path, 4)  # the cut-off line is skipped, step 5 is after the checkpoint
    assert train == rows[2] and validation == rows[1]
    assert metrics_at(tmp_path / "elsewhere", 4) == ({}, {})
    cfg = load_config(STAGE1_TOY)
    card = model_card(cfg, {"checkpoint": "ck", "step": 4, "stage": "stage1", "run_dir": "runs/x"}, 1234, "bf16",
                      ["metaworld"], {"metaworld": 20.0}, FAST, train, validation, {"vae": "copied (9 bytes)"})
    assert "step 4 of 160, stage1) of the run `runs/x`" in card and "1,234 parameters, bf16" in card
    assert "At step 2 (metrics.jsonl):\n\n- val/all/robot/loss_action: 0.5\n- val/all/robot/loss_rgb: 0.75" in card
    assert "training losses at step 3: loss 1.25, loss_action 0.4" in card and "metaworld 20 Hz" in card
    assert [parse_size(t) for t in ("5GB", "300kB", "2MiB", "1000")] == [5 * 10**9, 300_000, 2 * 2**20, 1000]
    for bad in ("5 parsecs", "-1GB", "", "GB"):
        with pytest.raises(Exception, match="size"):
            parse_size(bad)
