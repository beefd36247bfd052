"""Weight loading: errors that name the problem, reports of unmapped keys, initialisation of the new streams."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file, save_file

from awam_dist.model import AffordanceWAM
from awam_dist.model.weights import WeightLoadError, load_wan_weights
from tests.conftest import toy_config


@pytest.fixture
def official_dir(tmp_path):
    """The toy World's own weights written in the official layout (identity names without 'world.')."""
    model = AffordanceWAM(toy_config("model.codec.latent_channels=16").model)
    state = {k[len("world."):]: v.clone() for k, v in model.state_dict().items()
             if k.startswith("world.") and not k.startswith(("world.afd_", "world.heat_"))}
    save_file(state, tmp_path / "diffusion_pytorch_model.safetensors")
    return tmp_path, state


def test_loads_official_layout_and_initialises_streams_from_rgb(official_dir):
    path, state = official_dir
    model = AffordanceWAM(toy_config("model.codec.latent_channels=16").model)
    report = load_wan_weights(model, path)
    assert report.layout == "official" and not report.missing and not report.unmapped
    torch.testing.assert_close(model.world.blocks[1].self_attn.q.weight, state["blocks.1.self_attn.q.weight"])
    w = model.world
    for stream in ("afd", "heat"):
        torch.testing.assert_close(getattr(w, f"{stream}_patch_embedding").weight, w.patch_embedding.weight)
        torch.testing.assert_close(getattr(w, f"{stream}_head").modulation, w.head.modulation)
        assert not getattr(w, f"{stream}_embedding").any()
        assert report.initialised[f"world.{stream}_patch_embedding"] == "copied from world.patch_embedding"


def test_afd_of_another_width_keeps_its_fresh_init(official_dir):
    path, _ = official_dir
    model = AffordanceWAM(toy_config().model)  # codec latent 8 channels, RGB 16
    before = model.world.afd_patch_embedding.weight.clone()
    report = load_wan_weights(model, path)
    assert torch.equal(model.world.afd_patch_embedding.weight, before)
    assert "fresh" in report.initialised["world.afd_patch_embedding"]
    assert report.initialised["world.heat_head"] == "copied from world.head"


def test_unmapped_keys_are_reported_by_name(official_dir):
    path, state = official_dir
    state["img_emb.proj.0.weight"] = torch.ones(3)
    save_file(state, path / "diffusion_pytorch_model.safetensors")
    report = load_wan_weights(AffordanceWAM(toy_config().model), path)
    assert report.unmapped == ["img_emb.proj.0.weight"]


def test_extra_blocks_are_an_error_naming_them(official_dir):
    path, _ = official_dir
    with pytest.raises(WeightLoadError, match=r"no place in the World Expert.*blocks\.1\."):
        load_wan_weights(AffordanceWAM(toy_config("model.world.num_layers=1", "model.action.num_layers=1").model), path)
    report = load_wan_weights(
        AffordanceWAM(toy_config("model.world.num_layers=1", "model.action.num_layers=1").model), path, strict=False)
    assert report.unmapped and all(k.startswith("blocks.1.") for k in report.unmapped)


def test_missing_backbone_keys_are_an_error_naming_them(official_dir):
    path, state = official_dir
    del state["blocks.0.cross_attn.k.bias"]
    save_file(state, path / "diffusion_pytorch_model.safetensors")
    with pytest.raises(WeightLoadError, match=r"blocks\.0\.cross_attn\.k\.bias"):
        load_wan_weights(AffordanceWAM(toy_config().model), path)
    report = load_wan_weights(AffordanceWAM(toy_config().model), path, strict=False)
    assert report.missing == ["world.blocks.0.cross_attn.k.bias"]


def test_shape_mismatch_names_the_key(official_dir):
    path, _ = official_dir
    model = AffordanceWAM(toy_config("model.latent_channels=8").model)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    with pytest.raises(WeightLoadError, match=r"patch_embedding\.weight -> world\.patch_embedding\.weight"):
        load_wan_weights(model, path)
    assert all(torch.equal(v, before[k]) for k, v in model.state_dict().items())  # nothing half-loaded


def test_missing_directory(tmp_path):
    with pytest.raises(WeightLoadError, match="does not exist"):
        load_wan_weights(AffordanceWAM(toy_config().model), tmp_path / "nowhere")


def test_wrong_layout(tmp_path):
    save_file({"encoder.layer.0.weight": torch.ones(2)}, tmp_path / "model.safetensors")
    with pytest.raises(WeightLoadError, match="unrecognised key layout"):
        load_wan_weights(AffordanceWAM(toy_config().model), tmp_path)


def test_pickled_checkpoints_are_refused(tmp_path):
    torch.save({"x": torch.ones(1)}, tmp_path / "model.pth")
    with pytest.raises(WeightLoadError, match="never loaded"):
        load_wan_weights(AffordanceWAM(toy_config().model), tmp_path)


def test_missing_shard_listed_in_index(official_dir):
    path, _ = official_dir
    (path / "diffusion_pytorch_model.safetensors.index.json").write_text(
        '{"weight_map": {"patch_embedding.weight": "diffusion_pytorch_model-00001-of-00002.safetensors"}}')
    with pytest.raises(WeightLoadError, match="missing"):
        load_wan_weights(AffordanceWAM(toy_config().model), path)


def test_a_loaded_model_round_trips(official_dir, tmp_path):
    path, state = official_dir
    model = AffordanceWAM(toy_config().model)
    load_wan_weights(model, path)
    out = tmp_path / "again.safetensors"
    save_file({k[6:]: v.contiguous() for k, v in model.state_dict().items()
               if k.startswith("world.") and not k.startswith(("world.afd_", "world.heat_"))}, out)
    for k, v in load_file(out).items():
        assert torch.equal(v, state[k])
