"""World Expert == diffusers WanTransformer3DModel (streams and actions off), loaded from the
diffusers layout (single file and shards) and from the official Wan2.2 layout."""

from __future__ import annotations

import json

import pytest
import torch
from diffusers import WanTransformer3DModel
from safetensors.torch import save_file

from awam_dist.model import AffordanceWAM
from awam_dist.model.weights import load_wan_weights
from tests.conftest import toy_config

# diffusers' conversion script, official -> diffusers (applied in reverse here to write the official layout).
OFFICIAL_TO_DIFFUSERS = {
    "time_embedding.0": "condition_embedder.time_embedder.linear_1",
    "time_embedding.2": "condition_embedder.time_embedder.linear_2",
    "text_embedding.0": "condition_embedder.text_embedder.linear_1",
    "text_embedding.2": "condition_embedder.text_embedder.linear_2",
    "time_projection.1": "condition_embedder.time_proj",
    "modulation": "scale_shift_table",  # in blocks; the head's is handled in to_official
    "ffn.0": "ffn.net.0.proj",
    "ffn.2": "ffn.net.2",
    "self_attn.q": "attn1.to_q",
    "self_attn.k": "attn1.to_k",
    "self_attn.v": "attn1.to_v",
    "self_attn.o": "attn1.to_out.0",
    "self_attn.norm_q": "attn1.norm_q",
    "self_attn.norm_k": "attn1.norm_k",
    "cross_attn.q": "attn2.to_q",
    "cross_attn.k": "attn2.to_k",
    "cross_attn.v": "attn2.to_v",
    "cross_attn.o": "attn2.to_out.0",
    "cross_attn.norm_q": "attn2.norm_q",
    "cross_attn.norm_k": "attn2.norm_k",
    "norm3": "norm2",  # official norm3 (cross-attention norm) is diffusers' norm2
}

OVERRIDES = ("model.streams.afd=false", "model.streams.heat=false", "model.action.enabled=false",
             "model.latent_width=6", "model.image_width=96")


def to_official(key: str) -> str:
    if key == "scale_shift_table":
        return "head.modulation"
    if key.startswith("proj_out."):
        return key.replace("proj_out", "head.head", 1)
    for official, diffusers in sorted(OFFICIAL_TO_DIFFUSERS.items(), key=lambda kv: -len(kv[1])):
        if f".{diffusers}." in f".{key}.":
            return key.replace(diffusers, official, 1)
    return key


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """A tiny random diffusers Wan transformer with the toy World's sizes, saved in three layouts."""
    cfg = toy_config(*OVERRIDES).model
    w = cfg.world
    torch.manual_seed(0)
    ref = WanTransformer3DModel(
        patch_size=tuple(cfg.patch_size), num_attention_heads=w.num_heads, attention_head_dim=w.dim // w.num_heads,
        in_channels=cfg.latent_channels, out_channels=cfg.latent_channels, text_dim=w.text_dim,
        freq_dim=w.freq_dim, ffn_dim=w.ffn_dim, num_layers=w.num_layers, cross_attn_norm=True,
        qk_norm="rms_norm_across_heads", eps=w.eps,
    ).eval()
    with torch.no_grad():
        for p in ref.parameters():  # move every weight (norms included) off its default
            p.add_(0.05 * torch.randn_like(p))
    root = tmp_path_factory.mktemp("wan")
    ref.save_pretrained(root / "diffusers_single")
    ref.save_pretrained(root / "pipeline" / "transformer", max_shard_size="100KB")
    state = {to_official(k): v.contiguous() for k, v in ref.state_dict().items()}
    names = sorted(state)
    shards = {"model-00001-of-00002.safetensors": names[::2], "model-00002-of-00002.safetensors": names[1::2]}
    (root / "official").mkdir()
    for file, keys in shards.items():
        save_file({k: state[k] for k in keys}, root / "official" / file)
    index = {"metadata": {}, "weight_map": {k: f for f, keys in shards.items() for k in keys}}
    (root / "official" / "diffusion_pytorch_model.safetensors.index.json").write_text(json.dumps(index))
    assert len(list((root / "pipeline" / "transformer").glob("*.safetensors"))) > 1
    return cfg, ref, root


@pytest.mark.parametrize("layout", ["diffusers_single", "pipeline", "official"])
def test_world_expert_matches_diffusers(reference, layout):
    cfg, ref, root = reference
    model = AffordanceWAM(cfg).eval()
    report = load_wan_weights(model, root / layout)
    assert report.layout == ("official" if layout == "official" else "diffusers")
    assert not report.missing and not report.unmapped
    assert len(report.loaded) == len(list(model.world.parameters()))

    g = torch.Generator().manual_seed(7)
    b, c, h, w = 2, cfg.latent_channels, cfg.latent_height, cfg.latent_width
    latents = torch.randn(b, c, cfg.history_slots + cfg.future_slots, h, w, generator=g)
    text = torch.randn(b, 9, cfg.world.text_dim, generator=g)
    tau = torch.tensor([0.73, 0.21])
    # Per-token timesteps as Wan2.2 TI2V uses them: history tokens at 0, the rest at 1000 tau.
    per_slot = (h // 2) * (w // 2)
    timestep = torch.cat([torch.zeros(b, cfg.history_slots * per_slot),
                          (1000 * tau)[:, None].expand(b, cfg.future_slots * per_slot)], dim=1)
    with torch.no_grad():
        expected = ref(hidden_states=latents, timestep=timestep, encoder_hidden_states=text).sample
        history, future = latents[:, :, :cfg.history_slots], latents[:, :, cfg.history_slots:]
        got = model.velocities({"rgb": future}, tau, history, text)["rgb"]
        got_masked = model.velocities({"rgb": future}, tau, history, text, torch.ones(b, 9, dtype=torch.bool))["rgb"]
    assert got.shape == future.shape
    err = (got - expected[:, :, cfg.history_slots:]).abs().max().item()
    assert err < 1e-4, f"max abs error {err}"
    assert expected.abs().mean() > 0.1  # a non-trivial output
    torch.testing.assert_close(got_masked, got, atol=1e-6, rtol=0)
