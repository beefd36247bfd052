"""A FLOPs model of AffordanceWAM for tokens/s and MFU, from the model config alone.

Counts the matrix multiplications (2 FLOPs per multiply-add) of one sample's forward:

- World block (width d, FFN f, N World tokens of which V are RGB + afd, text of L tokens):
  q/k/v/o projections 8 N d^2; masked joint attention 4 d (V V + H N) with H = N - V heat
  queries over all World keys (the mask-free decomposition computes nothing else; the pairs come
  from the rule's layout, model/joint.py attention_layout, so they follow the rule); text
  cross-attention 4 N d^2 + 4 L d^2 + 4 N L d (keys and values from the d-wide text
  embedding); FFN 4 N d f.
- Action block (width a, FFN g, A = chunk + 1 tokens): q/k/v into the joint space and the
  output back 8 A a d; attention over [V World keys, A action keys] 4 A (V + A) d (N + A with
  ``heat_to_action``; with late fusion only the last block reads World keys, the others 4 A A d); text
  cross-attention 4 A a^2 + 4 L a^2 + 4 A L a; FFN 4 A a g.
- Each expert embeds the text (width D) once per call: 2 L (D w + w^2) for its width w.

Patch and time embeddings, norms, modulation, heads and the codec are left out (about 1% of
the World at full size). tests/test_flops.py checks the blocks against PyTorch's
FlopCounterMode. A trained pass costs 3x its forward (forward + backward for activations and
weights), a pass without gradient 1x. MFU divides the achieved FLOPs per second by the
device's dense BF16 peak (:func:`device_peak_flops`; None on CPU or an unknown device).
"""

from __future__ import annotations

import torch

from awam_dist.config import ModelConfig
from awam_dist.model.joint import attention_layout
from awam_dist.shapes import world_stream_tokens

# Dense BF16 tensor-core peaks (FLOP/s) by device-name substring, most specific first.
PEAK_BF16 = (("H100 PCIe", 756e12), ("H100", 989e12), ("H200", 989e12), ("GH200", 989e12), ("B200", 2250e12),
             ("A100", 312e12), ("L40S", 362e12), ("A10G", 125e12), ("L4", 121e12))


def attention_pairs(cfg: ModelConfig) -> tuple[int, int, int]:
    """(World tokens N, query-key pairs of the World's attention, World keys each action token reads) of one
    sample, from the rule's layout (model/joint.py attention_layout): V V + H N at the defaults."""
    layout = attention_layout(world_stream_tokens(cfg), cfg.streams.heat_to_action)
    pairs = sum((end - start) * keys for start, end, keys in layout.world_groups)
    return layout.world_tokens, pairs, layout.action_keys


def world_block_flops(cfg: ModelConfig, text_tokens: int) -> float:
    d, f, L = cfg.world.dim, cfg.world.ffn_dim, text_tokens
    n, pairs, _ = attention_pairs(cfg)
    return float(8 * n * d * d + 4 * d * pairs + 4 * n * d * d + 4 * L * d * d + 4 * n * L * d + 4 * n * d * f)


def action_block_flops(cfg: ModelConfig, text_tokens: int, reads_world: bool = True) -> float:
    a, g, d, L = cfg.action.dim, cfg.action.ffn_dim, cfg.world.dim, text_tokens
    keys = attention_pairs(cfg)[2] if reads_world else 0
    tokens = cfg.action.chunk + 1
    return float(8 * tokens * a * d + 4 * tokens * (keys + tokens) * d + 4 * tokens * a * a + 4 * L * a * a
                 + 4 * tokens * L * a + 4 * tokens * a * g)


def text_embedding_flops(text_dim: int, dim: int, text_tokens: int) -> float:
    """Linear(text_dim, dim), GELU, Linear(dim, dim) over the text tokens: once per expert call."""
    return float(2 * text_tokens * (text_dim * dim + dim * dim))


def world_forward_flops(cfg: ModelConfig, text_tokens: int) -> float:
    return (cfg.world.num_layers * world_block_flops(cfg, text_tokens)
            + text_embedding_flops(cfg.world.text_dim, cfg.world.dim, text_tokens))


def action_forward_flops(cfg: ModelConfig, text_tokens: int) -> float:
    if not cfg.action.enabled:
        return 0.0
    readers = 1 if cfg.streams.late_fusion else cfg.action.num_layers
    return (readers * action_block_flops(cfg, text_tokens)
            + (cfg.action.num_layers - readers) * action_block_flops(cfg, text_tokens, reads_world=False)
            + text_embedding_flops(cfg.world.text_dim, cfg.action.dim, text_tokens))


def micro_batch_flops(cfg: ModelConfig, path: str, text_tokens: int, batch_size: int, predicted_samples: int = 0,
                      predicted_world_steps: int = 0, world_trained: bool = True) -> float:
    """FLOPs of a micro-batch of ``batch_size`` samples taking ``path`` (schedule.MicroPlan names), of which
    ``predicted_samples`` had a predicted World made (``predicted_world_steps`` World forwards each)."""
    world = world_forward_flops(cfg, text_tokens)
    action = action_forward_flops(cfg, text_tokens) * cfg.loss.action_samples  # per clip: R draws (model/awam.py)
    w = 3.0 if world_trained else 1.0
    predicting = predicted_samples * predicted_world_steps * world
    if path == "codec":
        return 0.0
    if path == "world":
        return batch_size * w * world
    if path == "joint":
        return batch_size * (w * world + 3.0 * action)
    if path in ("fixed-clean", "fixed-predicted"):  # the condition World runs once more, without gradient
        return batch_size * (w * world + world + 3.0 * action) + predicting
    if path == "stage2":
        return batch_size * (world + 3.0 * action) + predicting
    raise ValueError(f"unknown micro-batch path {path!r}")


def validation_flops(cfg: ModelConfig, text_tokens: int, human_clips: float, robot_clips: float) -> float:
    """FLOPs of scoring ``human_clips`` + ``robot_clips`` validation clips (train/validation.py): one forward without
    gradient per clip, the joint objective: the World, and for a robot clip its ``loss.action_samples`` draws."""
    world = world_forward_flops(cfg, text_tokens)
    return (human_clips + robot_clips) * world + robot_clips * action_forward_flops(cfg, text_tokens) * cfg.loss.action_samples


def device_peak_flops(device: torch.device) -> float | None:
    if device.type != "cuda" or not torch.cuda.is_available():
        return None
    name = torch.cuda.get_device_name(device)
    return next((peak for key, peak in PEAK_BF16 if key in name), None)
