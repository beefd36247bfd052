"""Loading a policy for inference from a DCP checkpoint or an exported safetensors file, and one call of it on
frames from the toy MetaWorld shards."""

from __future__ import annotations

import numpy as np
import pytest

from awam_dist.config import load_config
from awam_dist.data.encoders import FrozenEncoders
from awam_dist.data.shards import read_samples
from awam_dist.infer.policy import load_policy
from awam_dist.infer.sampler import SamplerConfig
from tests.launch import STAGE1_TOY

FAST = SamplerConfig(world_steps=2, action_steps=2, refine_steps=2)


def observation(cfg):
    """A validation clip, its first observed frames and its instruction (state in the robot's own units)."""
    sample = read_samples(list(cfg.data.validation), "robot", cfg.model, 1, None, extra=("frames.npy",))[0]
    return sample, sample["frames"][: cfg.model.history_frames], sample["meta"]["instruction"]


@pytest.mark.slow
def test_policy_from_a_run_directory_and_from_its_export_act_alike(toy_run, tmp_path):
    from tools.export import export

    policy = load_policy(toy_run, sampler=FAST)
    sample, frames, instruction = observation(policy.cfg)
    state = sample["state"].numpy().astype(np.float32)  # read without statistics: the robot's own units
    actions = policy.act(frames, instruction, state, seed=3)
    assert actions.shape == (12, 7) and actions.dtype == np.float32 and np.isfinite(actions).all()
    assert np.array_equal(actions, policy.act(frames, instruction, state, seed=3))
    assert not np.array_equal(actions, policy.act(frames, instruction, state, seed=4))

    latest = toy_run / "checkpoints" / (toy_run / "checkpoints" / "latest").read_text().strip()
    exported = export(latest, tmp_path / "policy.safetensors", "fp32")
    again = load_policy(exported, sampler=FAST)
    np.testing.assert_allclose(again.act(frames, instruction, state, seed=3), actions, atol=1e-5)

    with pytest.raises(ValueError, match="frames must be uint8"):
        policy.act(frames[:3], instruction, state)
    with pytest.raises(ValueError, match="state must be"):
        policy.act(frames, instruction, state[:2])
    with pytest.raises(ValueError, match="not a checkpoint or run directory"):
        load_policy(tmp_path / "nothing")


@pytest.mark.slow
def test_the_history_the_policy_encodes_is_the_one_training_saw(toy_data):
    """The VAE is causal in time: 5 observed frames give the clip's 2 history latent slots."""
    cfg = load_config(STAGE1_TOY)
    sample, frames, _ = observation(cfg)
    encoders = FrozenEncoders.load(toy_data / "encoders", cfg.model)
    history = encoders.encode_video(frames[None]).astype(np.float32)[0]
    stored = sample["rgb"][:, : cfg.model.history_slots].numpy()
    np.testing.assert_allclose(history, stored, atol=2e-2)  # float16 storage


@pytest.mark.slow
def test_sample_tool_writes_the_chunk_and_the_preview(toy_run, toy_data, tmp_path):
    import json

    from tools.sample import main

    shard = sorted((toy_data / "val" / "robot").glob("*.tar"))[0]
    report = main(["--checkpoint", str(toy_run), "--shard", str(shard), "--index", "0", "--out", str(tmp_path),
                   "--seed", "1", "--world-steps", "2", "--action-steps", "2", "--refine-steps", "2"])
    actions = json.loads((tmp_path / "actions.json").read_text())
    assert len(actions) == 12 and all(len(row) == 7 for row in actions)
    assert np.isfinite(np.asarray(actions)).all() and len(report["target"]) == 12
    assert len(report["afd_peak_error_px"]) == 3 and (tmp_path / "preview.png").stat().st_size > 10_000
    with pytest.raises(SystemExit, match="out of range"):
        main(["--checkpoint", str(toy_run), "--shard", str(shard), "--index", "999", "--out", str(tmp_path)])

    # frames plus an instruction, encoded as the policy server encodes them
    from awam_dist.config import load_config

    _, frames, instruction = observation(load_config(STAGE1_TOY))
    np.save(tmp_path / "obs.npy", frames)
    report = main(["--checkpoint", str(toy_run), "--frames", str(tmp_path / "obs.npy"), "--instruction", instruction,
                   "--state", "0.1,0.6,0.2,0,0,0,1", "--out", str(tmp_path / "frames"), "--world-steps", "2",
                   "--action-steps", "2", "--refine-steps", "2"])
    assert "target" not in report and len(json.loads((tmp_path / "frames" / "actions.json").read_text())) == 12
    assert (tmp_path / "frames" / "preview.png").is_file()


@pytest.mark.slow
def test_the_policy_server_serves_the_real_policy_in_order_and_survives_bad_requests(toy_run):
    import threading

    from awam_dist.infer.client import PolicyClient, PolicyError
    from awam_dist.infer.server import PolicyServer, policy_handler

    policy = load_policy(toy_run, sampler=FAST)
    _, frames, instruction = observation(policy.cfg)
    state = np.zeros(7, np.float32)
    expected = {seed: policy.act(frames, instruction, state, seed=seed) for seed in range(4)}
    with PolicyServer(policy_handler(policy), port=0) as server:
        with PolicyClient(server.url) as client:
            np.testing.assert_array_equal(client.act(frames, instruction, state, seed=0), expected[0])
            with pytest.raises(PolicyError, match="frames must be uint8"):
                client.request({"frames": frames[:, :8], "instruction": instruction, "state": state})
            with pytest.raises(PolicyError, match=r"missing \['state'\]"):
                client.request({"frames": frames, "instruction": instruction})
            np.testing.assert_array_equal(client.act(frames, instruction, state, seed=1), expected[1])
        replies, errors = {}, []

        def ask(seed):
            try:
                with PolicyClient(server.url) as own:
                    replies[seed] = own.act(frames, instruction, state, seed=seed)
            except Exception as exc:  # noqa: BLE001 - reported below
                errors.append(exc)

        threads = [threading.Thread(target=ask, args=(seed,)) for seed in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=120)
        assert not errors and all(np.array_equal(replies[s], expected[s]) for s in range(4))
