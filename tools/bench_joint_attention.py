"""Benchmark: Masked Joint Self-Attention by the mask-free decomposition vs dense boolean-mask SDPA.

One full-width joint layer: a World block (3072 wide, FFN 14336, 24 x 128 heads) over
400 RGB + 240 afd + 240 heat tokens and an Action block (1024 wide, FFN 4096, q/k/v into
24 x 128) over 1 state + 12 action tokens, forward + backward, fp32 on the CPU; and the
attention core alone (given q, k, v). Both variants run in this one process, alternating,
and the script prints the medians and their ratio. The two outputs are also compared.

    python tools/bench_joint_attention.py [--repeats 3] [--threads N]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from awam_dist.model.action import frame_time
from awam_dist.model.joint import (
    action_attention,
    attention_layout,
    dense_masked_attention,
    joint_attention_mask,
    joint_layer,
    world_attention,
)
from awam_dist.model.wan import DiTBlock, TimeSegments, grid_positions, rope_angles

LENGTHS = {"rgb": 400, "afd": 240, "heat": 240}
ACTION_TOKENS = 13  # state + 12 action steps
HEADS, HEAD_DIM = 24, 128


def layer_inputs(tokens, dim, positions, text_tokens=64):
    time = TimeSegments(torch.zeros(1, 2, dim), 0.1 * torch.randn(1, 2, 6, dim), (1, tokens - 1))
    return {"x": torch.randn(1, tokens, dim), "time": time,
            "context": torch.randn(1, text_tokens, dim), "text_mask": None,
            "rope": rope_angles(positions, HEAD_DIM, 10000.0)}


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    world_block = DiTBlock(3072, 14336, HEADS, HEAD_DIM, HEADS, 1e-6)
    action_block = DiTBlock(1024, 4096, HEADS, HEAD_DIM, 1024 // 128, 1e-6)
    rgb = grid_positions(5, 8, 10)
    world_pos = torch.cat([rgb, rgb[160:], rgb[160:]])
    t = frame_time(torch.arange(ACTION_TOKENS, dtype=torch.float32) + 4, 4)  # state at frame 4, then 5..16
    action_pos = torch.stack([t, -torch.ones_like(t), -torch.ones_like(t)], -1)
    world = layer_inputs(sum(LENGTHS.values()), 3072, world_pos)
    action = layer_inputs(ACTION_TOKENS, 1024, action_pos)
    params = list(world_block.parameters()) + list(action_block.parameters())

    def layer(dense):
        def run():
            for p in params:
                p.grad = None
            w, a = joint_layer(world_block, action_block, world, action, LENGTHS, dense=dense)
            (w.square().mean() + a.square().mean()).backward()
        return run

    # Attention core alone, fed as in the model: World q/k/v and action q/k/v are separate tensors.
    n_world = sum(LENGTHS.values())
    world_qkv = [torch.randn(1, HEADS, n_world, HEAD_DIM, requires_grad=True) for _ in range(3)]
    action_qkv = [torch.randn(1, HEADS, ACTION_TOKENS, HEAD_DIM, requires_grad=True) for _ in range(3)]
    mask = joint_attention_mask({**LENGTHS, "action": ACTION_TOKENS})
    layout = attention_layout(LENGTHS)
    visible = layout.action_keys

    def core(dense):
        def run():
            (wq, wk, wv), (aq, ak, av) = world_qkv, action_qkv
            if dense:
                out = dense_masked_attention(torch.cat([wq, aq], 2), torch.cat([wk, ak], 2), torch.cat([wv, av], 2),
                                             mask)
                loss = out.square().mean()
            else:
                w = world_attention(wq, wk, wv, layout.world_groups)
                a = action_attention(aq, ak, av, wk[:, :, :visible], wv[:, :, :visible])
                loss = (w.square().sum() + a.square().sum()) / (w.numel() + a.numel())
            loss.backward()
        return run

    with torch.no_grad():
        fast_out = joint_layer(world_block, action_block, world, action, LENGTHS, dense=False)
        dense_out = joint_layer(world_block, action_block, world, action, LENGTHS, dense=True)
    err = max((a - b).abs().max().item() for a, b in zip(fast_out, dense_out))
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; tokens: {LENGTHS} + {ACTION_TOKENS} action")
    print(f"max |decomposition - dense| over the layer outputs: {err:.2e}")
    for name, variant, repeats in (("attention core", core, args.repeats * 5), ("whole joint layer", layer, args.repeats)):
        variant(True)(), variant(False)()  # warm-up
        dense_t, fast_t = [], []
        for _ in range(repeats):  # alternate so that machine noise hits both alike
            dense_t.append(timed(variant(True)))
            fast_t.append(timed(variant(False)))
        d, f = statistics.median(dense_t), statistics.median(fast_t)
        print(f"{name:18s} fwd+bwd: dense mask {d:.3f} s, decomposition {f:.3f} s, speed-up x{d / f:.2f}")


if __name__ == "__main__":
    main()
