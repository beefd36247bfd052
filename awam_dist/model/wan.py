"""Wan2.2 DiT building blocks shared by the World and Action Experts.

Numerics follow Wan2.2 ``wan/modules/model.py``: the residual stream is fp32, layer norms
and adaLN modulation are computed in fp32, and only the inputs of the linear layers are
cast to the weights' dtype (bf16 under FSDP mixed precision); the time
embedding is the 1000-scaled sinusoidal embedding (cos first) followed by an MLP; RoPE
rotates adjacent value pairs. Positions for RoPE are given explicitly per token (they may
be fractional), so the World's three streams and the Action Expert's tokens can share one
position scheme. Module and parameter names follow the official Wan2.2 key layout.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from awam_dist.model.joint import action_attention, world_attention

# Shapes in comments: B batch, L tokens, C width, H heads, D head dim.


def sinusoidal_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Wan's 1-D sinusoidal embedding: [..] timesteps (already scaled to [0, 1000]) -> [.., dim] fp32."""
    half = dim // 2
    freqs = torch.pow(10000.0, -torch.arange(half, device=t.device, dtype=torch.float64) / half)
    angles = t.to(torch.float64).unsqueeze(-1) * freqs
    return torch.cat([torch.cos(angles), torch.sin(angles)], dim=-1).float()


def rope_head_split(head_dim: int) -> tuple[int, int, int]:
    """Real dims of the (t, h, w) RoPE axes: 44/42/42 for a 128-dim head."""
    hw = 2 * (head_dim // 6)
    return head_dim - 2 * hw, hw, hw


def rope_angles(positions: torch.Tensor, head_dim: int, theta: float) -> tuple[torch.Tensor, torch.Tensor]:
    """cos/sin tables [L, D/2] (fp32) for token positions [L, 3] = (t, h, w), possibly fractional."""
    parts = []
    for axis, dim in enumerate(rope_head_split(head_dim)):
        inv_freq = 1.0 / theta ** (torch.arange(0, dim, 2, device=positions.device, dtype=torch.float64) / dim)
        parts.append(positions[:, axis].to(torch.float64).unsqueeze(-1) * inv_freq)
    angles = torch.cat(parts, dim=-1)
    return torch.cos(angles).float(), torch.sin(angles).float()


def apply_rope(x: torch.Tensor, rope: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """Rotate adjacent pairs of x [B, H, L, D] by the angles of ``rope`` ([L, D/2] each)."""
    cos, sin = rope
    pairs = x.float().unflatten(-1, (-1, 2))
    real, imag = pairs[..., 0], pairs[..., 1]
    rotated = torch.stack([real * cos - imag * sin, real * sin + imag * cos], dim=-1)
    return rotated.flatten(-2).type_as(x)


def grid_positions(slots: int, height: int, width: int, t_offset: float = 0.0, device=None) -> torch.Tensor:
    """(t, h, w) positions [slots*height*width, 3] of a patch grid in (t, h, w) raster order, made on ``device``."""
    t, h, w = torch.meshgrid(
        torch.arange(slots, dtype=torch.float32, device=device) + t_offset,
        torch.arange(height, dtype=torch.float32, device=device),
        torch.arange(width, dtype=torch.float32, device=device),
        indexing="ij",
    )
    return torch.stack([t, h, w], dim=-1).reshape(-1, 3)


class RopeTables:
    """RoPE cos/sin tables of fixed token positions, built once per device on that device.

    ``positions(device)`` makes the [L, 3] positions directly on the device (no host-to-device copy);
    the tables are computed from them on first use and kept. They are a plain cache rather than
    module buffers: they never enter a state dict, survive ``to_empty`` after a meta-device build
    and ``model.to(bf16)`` (which would round buffers), and are made outside inference mode so a
    table first built by inference can still be saved for a later backward.
    """

    def __init__(self, positions, head_dim: int, theta: float):
        self.positions, self.head_dim, self.theta = positions, head_dim, theta
        self.tables: dict[torch.device, tuple[torch.Tensor, torch.Tensor]] = {}

    def __call__(self, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        device = torch.device(device)
        if device not in self.tables:
            with torch.inference_mode(False), torch.no_grad():
                self.tables[device] = rope_angles(self.positions(device), self.head_dim, self.theta)
        return self.tables[device]


class LayerNormFP32(nn.LayerNorm):
    """LayerNorm evaluated in fp32, result in the input's dtype."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        weight = self.weight.float() if self.weight is not None else None
        bias = self.bias.float() if self.bias is not None else None
        return F.layer_norm(x.float(), self.normalized_shape, weight, bias, self.eps).type_as(x)


class _RMSNormKeepingInput(torch.autograd.Function):
    """F.rms_norm in fp32 whose backward keeps the (bf16) input and the [.., 1] fp32 row scale, not fp32 copies
    of the input and of the normalised rows (48 MB less per full-width World block and clip)."""

    @staticmethod
    def forward(ctx, x, weight, eps):
        xf = x.float()
        ctx.save_for_backward(x, weight, torch.rsqrt(xf.square().mean(-1, keepdim=True) + eps))
        return F.rms_norm(xf, (x.shape[-1],), weight.float(), eps).type_as(x)

    @staticmethod
    def backward(ctx, grad):
        x, weight, rstd = ctx.saved_tensors
        g, xhat = grad.float(), x.float() * rstd  # [.., C] fp32
        gw = g * weight.float()
        dx = rstd * (gw - xhat * (gw * xhat).mean(-1, keepdim=True))
        return dx.to(x.dtype), (g * xhat).flatten(0, -2).sum(0).to(weight.dtype), None


class RMSNormFP32(nn.RMSNorm):
    """RMSNorm evaluated in fp32 (Wan normalises q and k across all heads), result in the input's dtype."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _RMSNormKeepingInput.apply(x, self.weight, self.eps)


def modulate(normed: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """adaLN in fp32: normed * (1 + scale) + shift, cast to ``dtype``. normed [B, L, C]; shift/scale broadcast."""
    return (normed.float() * (1 + scale) + shift).to(dtype)


def gated_residual(x: torch.Tensor, y: torch.Tensor, gate: torch.Tensor) -> torch.Tensor:
    """x + y * gate on the fp32 residual stream. ``y`` may stay bf16: the product is computed in fp32
    (type promotion, exact upcast), and autograd then keeps the bf16 ``y``, not an fp32 copy."""
    return x.float() + y * gate


class _AdaLayerNorm(torch.autograd.Function):
    """LayerNorm without affine (fp32), then per-segment adaLN ``normed * (1 + scale) + shift``, cast to ``dtype``.

    The same values as ``per_segment(modulate, lengths, F.layer_norm(x.float(), ...), ...)``; its backward
    keeps x and the row statistics and recomputes the normalised rows, instead of keeping an fp32 copy of
    them (22 MB less per full-width World block and clip).
    """

    @staticmethod
    def forward(ctx, x, shift, scale, lengths, eps, dtype):
        normed, mean, rstd = torch.native_layer_norm(x.float(), (x.shape[-1],), None, None, eps)
        ctx.save_for_backward(x, scale, mean, rstd)
        ctx.lengths = lengths
        return per_segment(modulate, lengths, normed, vectors=(shift, scale), dtype=dtype)

    @staticmethod
    def backward(ctx, grad):
        x, scale, mean, rstd = ctx.saved_tensors
        normed, g = (x.float() - mean) * rstd, grad.float()  # [B, L, C] fp32
        parts = list(zip(g.split(ctx.lengths, 1), normed.split(ctx.lengths, 1)))
        d_shift = torch.cat([gs.sum(1, keepdim=True) for gs, _ in parts], 1)  # [B, G, C]
        d_scale = torch.cat([(gs * ns).sum(1, keepdim=True) for gs, ns in parts], 1)
        d_normed = per_segment(lambda gs, sc: gs * (1 + sc), ctx.lengths, g, vectors=(scale,))
        dx = rstd * (d_normed - d_normed.mean(-1, keepdim=True) - normed * (d_normed * normed).mean(-1, keepdim=True))
        return dx.to(x.dtype), d_shift, d_scale, None, None, None


def ada_layer_norm(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor, lengths: tuple[int, ...], eps: float,
                   dtype: torch.dtype) -> torch.Tensor:
    """adaLN of the residual stream x [B, L, C]: fp32 LayerNorm, then each segment's shift/scale [B, G, C]."""
    return _AdaLayerNorm.apply(x, shift, scale, tuple(lengths), eps, dtype)


class TimeSegments(NamedTuple):
    """adaLN inputs per sample and token segment: the sequence is G consecutive segments, each at one time.

    The World has [history (tau = 0) | every future token (tau_W)], the Action Expert [state (tau = 0) |
    action steps (tau_A)]. The modulation stays [B, G, ...] and is applied to token slices: no per-token
    [B, L, 6, C] tensor is ever built.
    """

    e: torch.Tensor  # [B, G, C] fp32: the output heads' modulation input
    e0: torch.Tensor  # [B, G, 6, C] fp32: the blocks' adaLN input
    lengths: tuple[int, ...]  # tokens per segment (G entries, summing to L)


def per_segment(fn, lengths: tuple[int, ...], x: torch.Tensor, *rest: torch.Tensor, vectors=(), **kwargs
                ) -> torch.Tensor:
    """``fn(x_g, *rest_g, *vectors_g, **kwargs)`` per segment g, concatenated over tokens.

    x and ``rest`` [B, L, ...] are sliced along L; each of ``vectors`` [B, G, C] gives segment g its
    [B, 1, C] row, broadcast over the segment's tokens.
    """
    if len(lengths) == 1:
        return fn(x, *rest, *(v[:, :1] for v in vectors), **kwargs)
    slices = [t.split(lengths, dim=1) for t in (x, *rest)]
    return torch.cat([fn(*(s[g] for s in slices), *(v[:, g:g + 1] for v in vectors), **kwargs)
                      for g in range(len(lengths))], dim=1)


class InputLinear(nn.Linear):
    """A Linear that casts its input to its weights' dtype.

    Input layers cast inside their own forward: a sharding wrapper may hold the weights in
    another dtype outside it (FSDP2 gathers bf16 weights only while the module runs).
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(x.to(self.weight.dtype))


class PatchEmbedding(nn.Conv3d):
    """Wan's patch embedding (a Conv3d with stride = kernel = patch); casts its input like InputLinear."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(x.to(self.weight.dtype))


def time_embedding_layers(freq_dim: int, dim: int) -> tuple[nn.Sequential, nn.Sequential]:
    """Wan's ``time_embedding`` (Linear, SiLU, Linear) and ``time_projection`` (SiLU, Linear to 6 C)."""
    embedding = nn.Sequential(InputLinear(freq_dim, dim), nn.SiLU(), nn.Linear(dim, dim))
    projection = nn.Sequential(nn.SiLU(), InputLinear(dim, 6 * dim))
    return embedding, projection


def embed_time(tau: torch.Tensor, embedding: nn.Sequential, projection: nn.Sequential):
    """tau [..] in [0, 1] -> e [.., C] (head modulation) and e0 [.., 6, C] (block adaLN), both fp32."""
    freq = sinusoidal_embedding(tau * 1000.0, embedding[0].in_features)
    e = embedding(freq).float()
    e0 = projection(e).float().unflatten(-1, (6, -1))
    return e, e0


def embed_time_segments(tau: torch.Tensor, clean_tokens: int, num_tokens: int, embedding: nn.Sequential,
                        projection: nn.Sequential) -> TimeSegments:
    """The first ``clean_tokens`` tokens at tau = 0, the other ``num_tokens - clean_tokens`` at tau [B].

    The embedding MLPs run on the two distinct values per sample, not on every token.
    """
    if clean_tokens == 0:
        e, e0 = embed_time(tau[:, None], embedding, projection)
        return TimeSegments(e, e0, (num_tokens,))
    e, e0 = embed_time(torch.stack([torch.zeros_like(tau), tau], dim=1), embedding, projection)  # [B, 2, C], [B, 2, 6, C]
    return TimeSegments(e, e0, (clean_tokens, num_tokens - clean_tokens))


class TextCondition(NamedTuple):
    """The text as one expert's blocks read it, computed once (:func:`encode_text`) and reusable by every
    evaluation on the same text: the embedded features, the attention mask and every block's
    cross-attention keys/values. Built without autograd state: for inference and predicted Worlds."""

    context: torch.Tensor  # [B, L_text, C] the expert's text embedding
    mask: torch.Tensor | None  # [B, 1, 1, L_text] bool, None = all valid
    kv: tuple[tuple[torch.Tensor, torch.Tensor], ...]  # per block: (k, v) [B, H, L_text, D]


def encode_text(text_embedding: nn.Module, blocks, text: torch.Tensor, text_mask: torch.Tensor | None
                ) -> TextCondition:
    """:class:`TextCondition` of umT5 features ``text`` [B, L, text_dim] for an expert's embedding and blocks."""
    context = text_embedding(text)
    mask = None if text_mask is None else text_mask[:, None, None, :]
    return TextCondition(context, mask, tuple(block.text_kv(context) for block in blocks))


def text_inputs(text_embedding: nn.Module, text, text_mask) -> tuple[torch.Tensor, torch.Tensor | None, tuple]:
    """(context, mask, per-block text K/V or Nones) of raw features (embedded now, K/V computed in each block)
    or of a :class:`TextCondition` (everything precomputed)."""
    if isinstance(text, TextCondition):
        return text.context, text.mask, text.kv
    return text_embedding(text), None if text_mask is None else text_mask[:, None, None, :], None


class TextEmbedding(nn.Sequential):
    """umT5 features -> model width: Linear, GELU(tanh), Linear (official ``text_embedding.{0,2}``)."""

    def __init__(self, text_dim: int, dim: int):
        super().__init__(InputLinear(text_dim, dim), nn.GELU(approximate="tanh"), nn.Linear(dim, dim))


class QKVProjection(nn.Module):
    """q/k/v projections with RMSNorm on q and k across heads, then RoPE; output [B, H, L, D]."""

    def __init__(self, dim: int, inner_dim: int, num_heads: int, eps: float):
        super().__init__()
        self.num_heads = num_heads
        self.q = nn.Linear(dim, inner_dim)
        self.k = nn.Linear(dim, inner_dim)
        self.v = nn.Linear(dim, inner_dim)
        self.norm_q = RMSNormFP32(inner_dim, eps=eps)
        self.norm_k = RMSNormFP32(inner_dim, eps=eps)

    def heads(self, x: torch.Tensor) -> torch.Tensor:
        return x.unflatten(-1, (self.num_heads, -1)).transpose(1, 2)

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None, rope=None):
        context = x if context is None else context
        q = self.heads(self.norm_q(self.q(x)))
        k = self.heads(self.norm_k(self.k(context)))
        v = self.heads(self.v(context))
        if rope is not None:
            q, k = apply_rope(q, rope), apply_rope(k, rope)
        return q, k, v


def merge_heads(x: torch.Tensor) -> torch.Tensor:
    """[B, H, L, D] -> [B, L, H*D]."""
    return x.transpose(1, 2).flatten(2)


class CrossAttention(QKVProjection):
    """Attention from tokens to text features; keys masked by ``text_mask`` ([B, 1, 1, L_text] bool or None).

    Its keys/values depend on the text alone: :meth:`text_kv` computes them, and ``forward`` takes them
    precomputed (``kv``) so inference computes them once per instruction, not once per evaluation
    (the same ops on the same inputs: results are bitwise those of computing them here)."""

    def __init__(self, dim: int, num_heads: int, eps: float):
        super().__init__(dim, dim, num_heads, eps)
        self.o = nn.Linear(dim, dim)

    def text_kv(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(k, v) [B, H, L_text, D] of the embedded text ``context`` [B, L_text, C]."""
        return self.heads(self.norm_k(self.k(context))), self.heads(self.v(context))

    def forward(self, x: torch.Tensor, context: torch.Tensor | None, text_mask: torch.Tensor | None = None,
                kv: tuple[torch.Tensor, torch.Tensor] | None = None):
        q = self.heads(self.norm_q(self.q(x)))
        k, v = self.text_kv(context) if kv is None else kv
        return self.o(merge_heads(F.scaled_dot_product_attention(q, k, v, attn_mask=text_mask)))


class FeedForward(nn.Sequential):
    """Linear, GELU(tanh), Linear (official ``ffn.{0,2}``)."""

    def __init__(self, dim: int, ffn_dim: int):
        super().__init__(nn.Linear(dim, ffn_dim), nn.GELU(approximate="tanh"), nn.Linear(ffn_dim, dim))


class SelfAttention(QKVProjection):
    """Self-attention projections; the attention itself is Masked Joint Self-Attention (joint.py)."""

    def __init__(self, dim: int, inner_dim: int, num_heads: int, eps: float):
        super().__init__(dim, inner_dim, num_heads, eps)
        self.o = nn.Linear(inner_dim, dim)


class DiTBlock(nn.Module):
    """One Wan2.2 block: adaLN self-attention, text cross-attention, adaLN FFN.

    The World Expert's blocks attend within the World (``groups``: the query runs and key
    counts of joint.attention_layout); the Action Expert's blocks pass ``world_kv`` and attend over
    [World keys, own keys]. Both return their own post-RoPE keys/values for the readers.
    Official names: ``norm3`` is the (affine) cross-attention norm, ``norm2`` the FFN norm.
    """

    def __init__(self, dim: int, ffn_dim: int, num_heads: int, head_dim: int, cross_heads: int, eps: float,
                 cross_attn_norm: bool = True):
        super().__init__()
        self.norm1 = LayerNormFP32(dim, eps=eps, elementwise_affine=False)
        self.self_attn = SelfAttention(dim, num_heads * head_dim, num_heads, eps)
        self.norm3 = LayerNormFP32(dim, eps=eps, elementwise_affine=True) if cross_attn_norm else nn.Identity()
        self.cross_attn = CrossAttention(dim, cross_heads, eps)
        self.norm2 = LayerNormFP32(dim, eps=eps, elementwise_affine=False)
        self.ffn = FeedForward(dim, ffn_dim)
        self.modulation = nn.Parameter(torch.randn(1, 6, dim) / dim**0.5)

    def attention_inputs(self, x, time: TimeSegments, rope):
        """Post-norm/RoPE q, k, v [B, H, L, D] and the adaLN state (six [B, G, C] fp32 vectors, segment lengths).

        x [B, L, C] fp32; ``time`` the per-segment time embedding (its e0 [B, G, 6, C])."""
        mod = (self.modulation.float().unsqueeze(0) + time.e0).unbind(2)  # 6 x [B, G, C]
        dtype = self.self_attn.q.weight.dtype
        q, k, v = self.self_attn(ada_layer_norm(x, mod[0], mod[1], time.lengths, self.norm1.eps, dtype), rope=rope)
        return (q, k, v), (mod, time.lengths)

    def text_kv(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """This block's cross-attention keys/values of the embedded text (a forward method of the FSDP2 unit)."""
        return self.cross_attn.text_kv(context)

    def finish(self, x, attn, state, context, text_mask, text_kv=None):
        """Everything after the self-attention core: o, gated residual, cross-attention, adaLN FFN.
        ``text_kv``: this block's :meth:`text_kv`, precomputed (then ``context`` is not read)."""
        mod, lengths = state
        dtype = self.self_attn.q.weight.dtype
        x = per_segment(gated_residual, lengths, x, self.self_attn.o(merge_heads(attn)), vectors=mod[2:3])
        x = x + self.cross_attn(self.norm3(x).to(dtype), context, text_mask, text_kv).float()
        normed = ada_layer_norm(x, mod[3], mod[4], lengths, self.norm2.eps, dtype)
        return per_segment(gated_residual, lengths, x, self.ffn(normed), vectors=mod[5:6])

    def forward(self, x, time: TimeSegments, context, text_mask, rope, groups=None, world_kv=None,
                text_kv=None):
        # x [B, L, C] fp32 residual stream; context [B, L_text, C]; rope: cos/sin [L, D/2]; text_kv: see finish
        (q, k, v), state = self.attention_inputs(x, time, rope)
        if world_kv is None:
            attn = world_attention(q, k, v, groups)
        else:
            attn = action_attention(q, k, v, *world_kv)
        return self.finish(x, attn, state, context, text_mask, text_kv), (k, v)


class Head(nn.Module):
    """Output head: fp32 norm, two-vector modulation from e, linear to patch values."""

    def __init__(self, dim: int, out_dim: int, eps: float):
        super().__init__()
        self.norm = LayerNormFP32(dim, eps=eps, elementwise_affine=False)
        self.head = nn.Linear(dim, out_dim)
        self.modulation = nn.Parameter(torch.randn(1, 2, dim) / dim**0.5)

    def forward(self, x: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        # x [B, L, C]; e [B, C] fp32: the time embedding of the segment x belongs to
        shift, scale = (self.modulation.float() + e[:, None]).unbind(1)  # [B, C] each
        return self.head(modulate(self.norm(x.float()), shift[:, None], scale[:, None], self.head.weight.dtype))


def init_wan_parameters(name: str, module: nn.Module, normal_linears: set[str], zero_linears: set[str]) -> None:
    """Wan's initialisation of ``module``'s own parameters (not its children's); ``name`` is its path.

    Linear: xavier-uniform weight, zero bias, except the time/text embedding layers in
    ``normal_linears`` (N(0, 0.02)) and the output heads in ``zero_linears`` (zeros).
    Patch embeddings (Conv3d): xavier-uniform over the flattened kernel, zero bias.
    adaLN tables (DiTBlock, Head): N(0, 1 / dim). Norms: identity. Working one module at a
    time lets the engine initialise full-size copies of single modules of a sharded model.
    """
    if isinstance(module, nn.Linear):
        if name in zero_linears:
            nn.init.zeros_(module.weight)
        elif name in normal_linears:
            nn.init.normal_(module.weight, std=0.02)
        else:
            nn.init.xavier_uniform_(module.weight)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.Conv3d):
        nn.init.xavier_uniform_(module.weight.flatten(1))
        nn.init.zeros_(module.bias)
    elif isinstance(module, (nn.LayerNorm, nn.RMSNorm)):
        module.reset_parameters()
    elif isinstance(module, (DiTBlock, Head)):
        nn.init.normal_(module.modulation, std=module.modulation.shape[-1] ** -0.5)


EMBEDDING_LINEARS = {"text_embedding.0", "text_embedding.2", "time_embedding.0", "time_embedding.2"}


__all__ = [
    "CrossAttention",
    "FeedForward",
    "Head",
    "InputLinear",
    "LayerNormFP32",
    "PatchEmbedding",
    "QKVProjection",
    "RopeTables",
    "RMSNormFP32",
    "DiTBlock",
    "SelfAttention",
    "TextCondition",
    "TextEmbedding",
    "encode_text",
    "text_inputs",
    "apply_rope",
    "gated_residual",
    "grid_positions",
    "merge_heads",
    "modulate",
    "rope_angles",
    "sinusoidal_embedding",
    "TimeSegments",
    "ada_layer_norm",
    "embed_time",
    "embed_time_segments",
    "per_segment",
    "init_wan_parameters",
    "time_embedding_layers",
]

