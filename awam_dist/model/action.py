"""Action Expert: a narrower Wan-style DiT that denoises the action chunk.

Tokens: one state token (a linear projection of the proprio state s) followed by T_A
action tokens (a linear projection of the noisy chunk). It has its own time embedding of
tau_A (the state token, a clean condition, gets tau = 0, as the World's history tokens do),
its own text embedding and cross-attention, and its own q/k/v/o into the World's joint
attention space (heads x head_dim = 24 x 128 at full size). Block i reads World block i's
keys/values (joint.py, attention (c)).

RoPE positions of action tokens: action step j shows future frame P + j; its temporal
coordinate is that frame's fractional latent-slot time t(f) = (f + (s - 1) / 2) / s for a
VAE temporal stride s, so slot k's frames are centred on the World's slot index k (frames
5-8 -> t = 1.625 .. 2.375 around slot 2). The state token sits at the last observed frame
(P - 1). Spatially every action and state token sits at the centre of the World's patch grid,
(h, w) = ((gh - 1) / 2, (gw - 1) / 2) = (3.5, 4.5) on the 8 x 10 grid: RoPE scores depend on
relative positions only, and from the centre the patch offsets are symmetric under the grid's
horizontal and vertical reflections, so no image region is favoured by construction (a corner
index such as (-1, -1), the earlier choice, is the top-left patch's neighbour and biases
action queries toward it). On an even grid the centre is fractional, so no action token
shares the position of a World patch either.
"""

from __future__ import annotations

import torch
from torch import nn

from awam_dist.config import ModelConfig
from awam_dist.model.wan import (
    EMBEDDING_LINEARS,
    DiTBlock,
    Head,
    InputLinear,
    TextCondition,
    TextEmbedding,
    RopeTables,
    embed_time_segments,
    encode_text,
    init_wan_parameters,
    text_inputs,
    time_embedding_layers,
)

def frame_time(frame: torch.Tensor, frames_per_slot: int) -> torch.Tensor:
    """Fractional latent-slot time of a video frame index."""
    return (frame + (frames_per_slot - 1) / 2) / frames_per_slot


class ActionExpert(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        a, w = cfg.action, cfg.world
        self.cfg = cfg
        self.head_dim = w.dim // w.num_heads  # joint attention space = the World's
        self.action_embedding = InputLinear(a.action_dim, a.dim)
        self.state_embedding = InputLinear(a.state_dim, a.dim)
        self.text_embedding = TextEmbedding(w.text_dim, a.dim)
        self.time_embedding, self.time_projection = time_embedding_layers(a.freq_dim, a.dim)
        self.blocks = nn.ModuleList(
            DiTBlock(a.dim, a.ffn_dim, w.num_heads, self.head_dim, a.dim // a.cross_head_dim, w.eps,
                     w.cross_attn_norm)
            for _ in range(a.num_layers)
        )
        self.head = Head(a.dim, a.action_dim, w.eps)
        self.rope = RopeTables(self.positions, self.head_dim, w.rope_theta)  # cos/sin [1 + T_A, D/2] per device

    def init_parameters(self, name: str, module: nn.Module) -> None:
        """Wan's scheme for one module's own parameters; the output head starts at zero."""
        init_wan_parameters(name, module, EMBEDDING_LINEARS, {"head.head"})

    def positions(self, device=None) -> torch.Tensor:
        """(t, h, w) RoPE positions [1 + T_A, 3] of [state, action steps], made on ``device``."""
        frames = torch.arange(self.cfg.action.chunk + 1, dtype=torch.float32, device=device) + self.cfg.history_frames - 1
        t = frame_time(frames, self.cfg.frames_per_slot)
        h = torch.full_like(t, (self.cfg.latent_height // self.cfg.patch_size[1] - 1) / 2)  # the grid's centre
        w = torch.full_like(t, (self.cfg.latent_width // self.cfg.patch_size[2] - 1) / 2)
        return torch.stack([t, h, w], dim=-1)

    def encode_text(self, text: torch.Tensor, text_mask: torch.Tensor | None) -> TextCondition:
        """The text embedding and every block's cross-attention K/V, once for all evaluations on this text."""
        return encode_text(self.text_embedding, self.blocks, text, text_mask)

    def forward(self, action: torch.Tensor, tau_a: torch.Tensor, state: torch.Tensor,
                world_kv: list[tuple[torch.Tensor, torch.Tensor]], text: torch.Tensor,
                text_mask: torch.Tensor | None) -> torch.Tensor:
        """Velocity of the noisy chunk. action [B, T_A, d_A]; tau_a [B]; state [B, d_s];
        world_kv: per block, the World keys/values this block reads ([B, H, L_read, D] each); text [B, L, text_dim]
        or its precomputed :meth:`encode_text` (which holds the mask)."""
        x = torch.cat([self.state_embedding(state)[:, None], self.action_embedding(action)], 1).float()  # fp32 stream
        # The state token is clean (tau = 0), the action steps are at tau_A: two segments.
        time = embed_time_segments(tau_a, 1, x.shape[1], self.time_embedding, self.time_projection)
        context, mask, text_kv = text_inputs(self.text_embedding, text, text_mask)
        rope = self.rope(x.device)
        for block, kv, block_text in zip(self.blocks, world_kv, text_kv or [None] * len(self.blocks), strict=True):
            x, _ = block(x, time, context, mask, rope, world_kv=kv, text_kv=block_text)
        return self.head(x[:, 1:], time.e[:, -1])
