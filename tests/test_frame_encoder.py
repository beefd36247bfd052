"""The frozen EfficientNet-Lite0 frame encoder: TF "SAME" padding, the ImageNet weights it loads, slot frames,
the calibrated projection, saving and loading through FrozenEncoders, and the builder's option."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from awam_dist.config import load_config
from awam_dist.data.efficientnet_lite import EfficientNetLite0Features, SameConv2d, imagenet_weights, stage_blocks
from awam_dist.data.encoders import FrozenEncoders, VideoDecoder
from awam_dist.data.frame_encoder import FrameEncoderConfig, FrameFeatureEncoder, NoDecoder, is_frame_encoder
from awam_dist.data.shards import read_samples
from awam_dist.shapes import clip_frames
from tests.launch import REPO

SMALL = load_config(REPO / "configs" / "stage1_small.yaml").model
TOY = load_config(REPO / "configs" / "stage1_toy.yaml").model


def toy_frames(toy_data, n: int = 24) -> np.ndarray:
    """The first ``n`` MetaWorld frames of the toy data set's robot clips (its random encoders keep them in each)."""
    source = {"name": "robot", "kind": "robot", "shards": [str(toy_data / "robot" / "*.tar")]}
    clips = read_samples([source], "robot", TOY, -(-n // clip_frames(TOY)), extra=("frames.npy",))
    return np.concatenate([clip["frames"] for clip in clips])[:n]


def test_same_padding_is_tensorflows():
    """Output ceil(in / stride), the odd pixel of padding after: on a 9 x 10 input a stride-2 3 x 3 kernel pads rows
    1 / 1 and columns 0 / 1, a 5 x 5 one rows 2 / 2 and columns 1 / 2; stride 1 pads (k - 1) / 2 each side."""
    torch.manual_seed(0)
    x = torch.randn(1, 2, 9, 10)
    for k, pads in ((3, (0, 1, 1, 1)), (5, (1, 2, 2, 2))):  # F.pad order: left, right, top, bottom
        conv = SameConv2d(2, 3, k, stride=2)
        assert conv(x).shape[-2:] == (5, 5)
        torch.testing.assert_close(conv(x), F.conv2d(F.pad(x, pads), conv.weight, stride=2))
    conv = SameConv2d(2, 3, 5)
    torch.testing.assert_close(conv(x), F.conv2d(x, conv.weight, padding=2))


def test_stage_cut():
    assert stage_blocks(16) == (11, 112) and stage_blocks(8) == (5, 40) and stage_blocks(32) == (16, 320)
    assert EfficientNetLite0Features(16)(torch.zeros(1, 3, 128, 128)).shape == (1, 112, 8, 8)
    with pytest.raises(ValueError, match="strides 2, 4, 8, 16 and 32"):
        stage_blocks(12)


def test_the_network_is_the_weights_own(toy_data):
    """Parity with efficientnet-lite-pytorch, the implementation the wheel's weights were converted for (at the
    224 x 224 its convolutions pad for), through every block: the same state dict, the same features."""
    import efficientnet_lite_pytorch as reference_package  # a test dependency (pyproject.toml)

    frames = torch.from_numpy(toy_frames(toy_data, 6)).permute(0, 3, 1, 2).float()
    frames = F.interpolate(frames, size=224, mode="bilinear")
    reference = reference_package.EfficientNet.from_pretrained("efficientnet-lite0",
                                                               weights_path=str(imagenet_weights())).eval()
    mine = EfficientNetLite0Features(32).eval()
    mine.load_imagenet(imagenet_weights())
    with torch.no_grad():
        expected = reference._swish(reference._bn0(reference._conv_stem((frames - 127.0) / 128.0)))
        for block in reference._blocks:
            expected = block(expected)
        torch.testing.assert_close(mine(frames), expected, rtol=1e-5, atol=1e-4)
        assert expected.abs().max() > 1.0  # not a network of zeros


def test_slot_frames_projection_and_round_trip(toy_data, tmp_path):
    """Slot k reads frame 4k only; calibrated latents are centred with the stored spread per channel; saved and
    loaded through FrozenEncoders the latents are identical; there is no decoder."""
    frames = toy_frames(toy_data, 17)
    frames = F.interpolate(torch.from_numpy(frames).permute(0, 3, 1, 2).float(), size=128).round().clamp(0, 255)
    frames = frames.to(torch.uint8).permute(0, 2, 3, 1).numpy()
    encoders = FrozenEncoders.with_frame_encoder(SMALL, frames)
    video = encoders.vae
    assert video.config.explained_variance > 0.3 and len(video.config.latents_std) == SMALL.latent_channels
    proj = video.projection.double()
    torch.testing.assert_close(proj @ proj.T, torch.eye(SMALL.latent_channels, dtype=torch.double))

    z = encoders.encode_video(frames[None]).astype(np.float32)  # [1, 16, 5, 8, 8]
    assert z.shape == (1, SMALL.latent_channels, 5, 8, 8)
    assert abs(z.mean()) < 0.1 and 0.8 < z.std() < 1.2  # normalised on the frames it was calibrated on
    changed = frames.copy()
    changed[[1, 2, 3, 5, 6, 7]] = 255 - changed[[1, 2, 3, 5, 6, 7]]  # frames that no slot is encoded from
    np.testing.assert_array_equal(encoders.encode_video(changed[None]), encoders.encode_video(frames[None]))
    changed[4] = 255 - changed[4]  # slot 1's frame
    moved = encoders.encode_video(changed[None]).astype(np.float32) != z
    assert moved[:, :, 1].any() and not moved[:, :, [0, 2, 3, 4]].any()

    encoders.save(tmp_path / "encoders")
    assert is_frame_encoder(tmp_path / "encoders" / "vae") and (tmp_path / "encoders" / "RANDOM").exists()
    loaded = FrozenEncoders.load(tmp_path / "encoders", SMALL)
    assert isinstance(loaded.vae, FrameFeatureEncoder) and loaded.random
    np.testing.assert_array_equal(loaded.encode_video(frames[None]), encoders.encode_video(frames[None]))
    with pytest.raises(NoDecoder):
        loaded.decode_video(z)
    with pytest.raises(NoDecoder):
        VideoDecoder(tmp_path / "encoders" / "vae", SMALL)


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="known are efficientnet-lite0"):
        FrameFeatureEncoder(FrameEncoderConfig(backbone="resnet18"))
    encoder = FrameFeatureEncoder(FrameEncoderConfig(z_dim=16)).train()
    assert not encoder.training and not encoder.backbone._bn0.training  # frozen: never batch statistics
    with pytest.raises(ValueError, match="fewer than 16 components"):
        encoder.calibrate(np.zeros((1, 16, 16, 3), np.uint8))  # one 1 x 1 feature vector
    with pytest.raises(ValueError, match="does not fill latent slots"):
        encoder(torch.zeros(1, 3, 6, 32, 32))


def test_builder_option(tmp_path, capsys):
    """--frame-encoder needs --toy, and is recorded in build.json's settings only when given (older builds match)."""
    from tools.build_metaworld import parse, settings_of

    for refused in (["--out", str(tmp_path), "--episodes", "1"], ["--toy", "--vae", "v", "--text-encoder", "t"]):
        with pytest.raises(SystemExit):
            parse([*refused, "--frame-encoder", "efficientnet-lite0"])
    assert "--frame-encoder replaces the tiny random VAE" in capsys.readouterr().err
    args = parse(["--toy", "--out", str(tmp_path), "--frame-encoder", "efficientnet-lite0"])
    assert settings_of(args, load_config(args.config))["frame_encoder"] == "efficientnet-lite0"
    plain = parse(["--toy", "--out", str(tmp_path)])
    assert "frame_encoder" not in settings_of(plain, load_config(plain.config))


def test_a_policy_acts_through_a_frame_encoder(toy_run, toy_data, tmp_path):
    """The inference path takes a frame-encoder folder as it takes a VAE's: the 5 observed frames encode to the
    history slots of the whole clip's encoding (one frame per slot, no temporal context), and the chunk comes out."""
    from awam_dist.infer.policy import load_policy
    from awam_dist.infer.sampler import SamplerConfig

    cfg = load_config(REPO / "configs" / "stage1_toy.yaml")
    sample = read_samples(list(cfg.data.validation), "robot", cfg.model, 1, None, extra=("frames.npy",))[0]
    encoders = FrozenEncoders.with_frame_encoder(cfg.model, toy_frames(toy_data))
    encoders.save(tmp_path / "encoders")
    fast = SamplerConfig(world_steps=2, action_steps=2, refine_steps=2)
    policy = load_policy(toy_run, encoders=tmp_path / "encoders", sampler=fast)
    assert isinstance(policy.encoders.vae, FrameFeatureEncoder)
    frames = sample["frames"][: cfg.model.history_frames]
    whole = encoders.encode_video(sample["frames"][None])[0, :, : cfg.model.history_slots]
    np.testing.assert_array_equal(policy.encoders.encode_video(frames[None])[0], whole)
    actions = policy.act(frames, sample["meta"]["instruction"], sample["state"].numpy().astype(np.float32), seed=0)
    assert actions.shape == (12, 7) and np.isfinite(actions).all()
