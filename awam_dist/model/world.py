"""World Expert: the Wan2.2-TI2V DiT over three future-World streams (RGB, afd, heat).

Token layout, one sequence per sample::

    [RGB history (history_slots) | RGB future (future_slots) | afd (future_slots) | heat (future_slots)]

Each slot is a (latent_height / 2) x (latent_width / 2) patch grid. RGB patches use Wan's
patch embedding and head; afd and heat have their own patch embeddings, heads and a
learned per-stream embedding, and reuse the RGB future slots' RoPE positions so attention
can relate aligned positions. History tokens have tau = 0 (they are clean conditions);
every future token of every stream has the shared World time tau_W. With afd and heat
off, this module is exactly Wan2.2's ``WanModel`` (tested against diffusers).

``forward`` also returns every block's post-RoPE keys/values, ordered [RGB, afd, heat],
for the Action Expert to read (Masked Joint Self-Attention, joint.py).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from awam_dist.config import ModelConfig
from awam_dist.model.joint import attention_layout
from awam_dist.model.wan import (
    EMBEDDING_LINEARS,
    DiTBlock,
    Head,
    PatchEmbedding,
    TextCondition,
    TextEmbedding,
    RopeTables,
    embed_time_segments,
    encode_text,
    grid_positions,
    init_wan_parameters,
    text_inputs,
    time_embedding_layers,
)
from awam_dist.shapes import world_stream_tokens


class WorldExpert(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        w = cfg.world
        self.cfg = cfg
        self.patch = tuple(cfg.patch_size)
        self.grid = (cfg.latent_height // self.patch[1], cfg.latent_width // self.patch[2])
        self.head_dim = w.dim // w.num_heads
        patch_values = math.prod(self.patch)
        c = cfg.latent_channels

        self.patch_embedding = PatchEmbedding(c, w.dim, self.patch, self.patch)
        self.text_embedding = TextEmbedding(w.text_dim, w.dim)
        self.time_embedding, self.time_projection = time_embedding_layers(w.freq_dim, w.dim)
        self.blocks = nn.ModuleList(
            DiTBlock(w.dim, w.ffn_dim, w.num_heads, self.head_dim, w.num_heads, w.eps, w.cross_attn_norm)
            for _ in range(w.num_layers)
        )
        self.head = Head(w.dim, c * patch_values, w.eps)
        self.streams = ["rgb"]
        if cfg.streams.afd:
            self.streams.append("afd")
            self.afd_patch_embedding = PatchEmbedding(cfg.codec.latent_channels, w.dim, self.patch, self.patch)
            self.afd_embedding = nn.Parameter(torch.zeros(w.dim))
            self.afd_head = Head(w.dim, cfg.codec.latent_channels * patch_values, w.eps)
        if cfg.streams.heat:
            self.streams.append("heat")
            self.heat_patch_embedding = PatchEmbedding(c, w.dim, self.patch, self.patch)
            self.heat_embedding = nn.Parameter(torch.zeros(w.dim))
            self.heat_head = Head(w.dim, c * patch_values, w.eps)

        per_slot = self.grid[0] * self.grid[1]
        self.history_tokens = cfg.history_slots * per_slot
        self.future_tokens = cfg.future_slots * per_slot  # per stream
        self.num_tokens = self.history_tokens + self.future_tokens * len(self.streams)
        # which queries read which keys, and how many World tokens the Action Expert reads: from joint.attends()
        self.layout = attention_layout(world_stream_tokens(cfg), cfg.streams.heat_to_action)
        self.rope = RopeTables(self.positions, self.head_dim, w.rope_theta)  # cos/sin [num_tokens, D/2] per device

    def stream_modules(self, stream: str) -> tuple[PatchEmbedding, Head]:
        """(patch embedding, head) of a stream."""
        if stream == "rgb":
            return self.patch_embedding, self.head
        return getattr(self, f"{stream}_patch_embedding"), getattr(self, f"{stream}_head")

    def init_parameters(self, name: str, module: nn.Module) -> None:
        """Wan2.2's initialisation of one module's own parameters; stream embeddings start at zero."""
        heads = {f"{prefix}head.head" for prefix in ("", "afd_", "heat_")}
        init_wan_parameters(name, module, EMBEDDING_LINEARS, heads)
        if name == "":  # the World itself owns the stream embeddings
            for stream in self.streams[1:]:
                nn.init.zeros_(getattr(module, f"{stream}_embedding"))

    def positions(self, device=None) -> torch.Tensor:
        """(t, h, w) RoPE positions [num_tokens, 3], made on ``device``: afd and heat reuse the RGB future slots'."""
        slots = self.cfg.history_slots + self.cfg.future_slots
        rgb = grid_positions(slots, *self.grid, device=device)
        future = rgb[self.history_tokens:]
        return torch.cat([rgb] + [future] * (len(self.streams) - 1))

    def encode_text(self, text: torch.Tensor, text_mask: torch.Tensor | None) -> TextCondition:
        """The text embedding and every block's cross-attention K/V, once for all evaluations on this text."""
        return encode_text(self.text_embedding, self.blocks, text, text_mask)

    def patchify(self, embedding: PatchEmbedding, latents: torch.Tensor) -> torch.Tensor:
        """[B, C, S, h, w] -> tokens [B, S*h/2*w/2, dim] in (slot, row, column) order."""
        return embedding(latents).flatten(2).transpose(1, 2)

    def unpatchify(self, tokens: torch.Tensor, channels: int) -> torch.Tensor:
        """Head output [B, S*gh*gw, pt*ph*pw*C] -> latents [B, C, S*pt, gh*ph, gw*pw]."""
        pt, ph, pw = self.patch
        gh, gw = self.grid
        b = tokens.shape[0]
        x = tokens.reshape(b, -1, gh, gw, pt, ph, pw, channels)
        return x.permute(0, 7, 1, 4, 2, 5, 3, 6).flatten(6, 7).flatten(4, 5).flatten(2, 3)

    def forward(self, world: dict[str, torch.Tensor], tau_w: torch.Tensor, history: torch.Tensor,
                text: torch.Tensor, text_mask: torch.Tensor | None, heads: bool = True, keep_kv: bool = True):
        """World velocities (one entry per stream, future slots only) and per-block (k, v).

        world: {'rgb': [B, C, F, h, w], 'afd': [B, C_afd, F, h, w], 'heat': [B, C, F, h, w]} noisy latents;
        tau_w [B]; history [B, C, history_slots, h, w] clean; text [B, L, text_dim] (or its
        precomputed :meth:`encode_text`, which then also holds the mask); text_mask [B, L] bool or None (all
        valid). ``heads=False`` skips the output heads; ``keep_kv=False`` returns no keys/values (so activation
        checkpointing can free them in World-only passes).
        """
        missing = [s for s in self.streams if s not in world]
        if missing:
            raise KeyError(f"world latents lack the enabled streams {missing}; got {sorted(world)}")
        tokens = [self.patchify(self.patch_embedding, torch.cat([history, world["rgb"]], dim=2))]
        for stream in self.streams[1:]:
            embedded = self.patchify(self.stream_modules(stream)[0], world[stream])
            tokens.append(embedded + getattr(self, f"{stream}_embedding").to(embedded.dtype))
        x = torch.cat(tokens, dim=1).float()  # [B, L, dim], the fp32 residual stream

        # History tokens are clean (tau = 0); every future token of every stream has tau_W: two segments.
        time = embed_time_segments(tau_w, self.history_tokens, self.num_tokens, self.time_embedding,
                                   self.time_projection)  # e [B, 2, C], e0 [B, 2, 6, C]
        context, mask, text_kv = text_inputs(self.text_embedding, text, text_mask)
        text_kv = text_kv or [None] * len(self.blocks)
        rope = self.rope(x.device)
        kv = []
        for block, block_text in zip(self.blocks, text_kv, strict=True):
            x, block_kv = block(x, time, context, mask, rope, groups=self.layout.world_groups, text_kv=block_text)
            if keep_kv:
                kv.append(block_kv)
        if not heads:
            return {}, kv

        out = {}
        start = self.history_tokens
        for stream in self.streams:
            head = self.stream_modules(stream)[1]
            end = start + self.future_tokens
            channels = head.head.out_features // math.prod(self.patch)
            out[stream] = self.unpatchify(head(x[:, start:end], time.e[:, -1]), channels)  # future: tau_W
            start = end
        return out, kv
