"""Activation memory of one full-width joint layer per clip: what the forward keeps for the backward.

    .venv/bin/python tools/bench_activations.py [--device cpu|meta] [--layers 1] [--batch 1] [key=value ...]

Builds AffordanceWAM at the paper's widths (configs/model/awam_5b.yaml: 880 World tokens =
400 RGB + 240 afd + 240 heat, 1 state + 12 action tokens) with ``--layers`` World and Action
layers (default 1: one joint layer), in the dtypes FSDP2 computes them in
(parallelize.fsdp_groups: blocks and embeddings bf16; time embeddings, heads and codec fp32),
and runs one robot clip through ``model.loss`` (joint path) for each
``dist.activation_checkpointing`` mode, with parallelize's own checkpointing applied. Two
numbers per mode, both excluding parameters and the input batch:

- ``saved``: unique storages handed to autograd's saved-tensor hooks during the forward
  (``torch.autograd.graph.saved_tensors_hooks``). Activation checkpointing installs its own
  hooks inside a block, so with checkpointing this counts only what lives outside the blocks;
- ``retained``: every storage created during the forward (a TorchDispatchMode registers a weak
  reference to each op output's storage) that is still alive when the loss is returned: the
  saved tensors, the block inputs that checkpointing keeps for its recomputation, and the
  outputs that selective checkpointing stores. This is the activation memory of a micro-batch
  on the way into backward, and what tools/memory_plan.py scales by layers and micro-batch.

On the meta device (``--device meta``, the default; nothing is computed, a second) the
counts equal the CPU run's (``--device cpu``, about a minute on 2 cores; tests/test_model.py
checks the toy model on both). The breakdown lists the largest retained groups by
(dtype, shape) with their producing op.
"""

from __future__ import annotations

import argparse
import contextlib
import weakref
from collections import defaultdict
from pathlib import Path

import torch
import torch.nn.functional as F
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten


from awam_dist.config import load_config  # noqa: E402
from awam_dist.distributed.parallelize import apply_activation_checkpointing, fsdp_groups  # noqa: E402
from awam_dist.model.awam import AffordanceWAM  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
FULL = REPO / "configs" / "model" / "awam_5b.yaml"
MODES = ("off", "selective", "full")
MB = 2**20


class _Retained(TorchDispatchMode):
    """Weak references to the storage of every op output, with the op that made it."""

    def __init__(self):
        super().__init__()
        self.storages: dict[int, tuple[weakref.ref, int, str, torch.dtype, tuple, str]] = {}
        self.region = "other"  # set by the block hooks of measure()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for t in tree_flatten(out)[0]:
            if isinstance(t, torch.Tensor):
                s = t.untyped_storage()
                known = self.storages.get(id(s))
                if known is None or known[0]() is not s:  # new, or a dead storage's id reused
                    self.storages[id(s)] = (weakref.ref(s), s.nbytes(), str(func.overloadpacket.__name__), t.dtype,
                                            tuple(t.shape), self.region)
        return out

    def alive(self, exclude: set[int]) -> list[tuple[int, str, torch.dtype, tuple, str]]:
        rows = []
        for ref, *row in self.storages.values():
            s = ref()
            if s is not None and id(s) not in exclude:
                rows.append(tuple(row))
        return rows


def build(config: Path | str = FULL, overrides: list[str] = (), layers: int | None = 1,
          device: str = "meta") -> AffordanceWAM:
    """The model at ``config``'s widths with ``layers`` World and Action layers, in FSDP2's compute dtypes."""
    extra = [] if layers is None else [f"model.world.num_layers={layers}", f"model.action.num_layers={layers}"]
    cfg = load_config(config, [*extra, *overrides]).model
    torch.manual_seed(0)
    with torch.device(device):
        model = AffordanceWAM(cfg)
    for group in fsdp_groups(model):
        if not group.in_fp32:
            for m in group.modules:
                m.to(torch.bfloat16)
    return model


def clip(model: AffordanceWAM, batch_size: int, device: str, text_tokens: int = 16) -> tuple[dict, dict]:
    """One robot micro-batch and its noise draws, made on ``device`` (no copy is measured)."""
    g = torch.Generator().manual_seed(0)
    with torch.device("cpu"):
        batch = model.example_batch(batch_size, robot=True, generator=g, text_tokens=text_tokens)
        noise = model.draw_noise(batch_size, g)
    return ({k: v.to(device) for k, v in batch.items()}, {k: v.to(device) for k, v in noise.items()})


@contextlib.contextmanager
def cpu_attention_on_meta(device: str):
    """On the meta device, SDPA would take its math path (which keeps the softmax); route it to the fused kernel
    the CPU (and, with the same saved tensors, a GPU's flash attention) runs, so that meta counts equal CPU counts."""
    if device != "meta":
        yield
        return
    real = F.scaled_dot_product_attention

    def fused(q, k, v, attn_mask=None, **kwargs):
        return torch.ops.aten._scaled_dot_product_flash_attention_for_cpu(q, k, v, attn_mask=attn_mask, **kwargs)[0]

    F.scaled_dot_product_attention = fused
    try:
        yield
    finally:
        F.scaled_dot_product_attention = real


def measure(model: AffordanceWAM, batch: dict, noise: dict, objective: str = "flow") -> dict:
    """Saved and retained bytes of one ``model.loss`` forward (joint path); see the module docstring.

    Each storage is attributed to the region that made it: 'layer' (inside a World or an Action
    block: what scales with the layer count) or 'other' (embeddings, heads, codec, loss).
    """
    exclude = {id(p.untyped_storage()) for p in model.parameters()}
    exclude |= {id(t.untyped_storage()) for t in [*batch.values(), *noise.values()]}
    retained = _Retained()
    saved: dict[int, tuple[int, str]] = {}

    def pack(t: torch.Tensor):
        s = t.untyped_storage()
        if id(s) not in exclude and id(s) not in saved:
            made = retained.storages.get(id(s))
            saved[id(s)] = (s.nbytes(), made[-1] if made and made[0]() is s else retained.region)
        return t

    def enter(*_):
        retained.region = "layer"

    def leave(*_):
        retained.region = "other"

    hooks = []
    for block in [*model.world.blocks, *(model.action.blocks if model.action is not None else [])]:
        hooks += [block.register_forward_pre_hook(enter), block.register_forward_hook(leave)]
    try:
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t), retained:
            if objective == "flow":
                terms = model.loss(batch, noise=noise, action_path="joint")
            else:  # Stage II: the frozen World runs without autograd state, the Action Expert trains
                terms = model(batch, objective="adaptation", noise=noise)
    finally:
        for h in hooks:
            h.remove()
    exclude |= {id(t.untyped_storage()) for t in terms.values()}
    rows = retained.alive(exclude)
    groups = defaultdict(int)
    for nbytes, op, dtype, shape, region in rows:
        groups[(region, op, str(dtype).removeprefix("torch."), shape)] += nbytes
    out = {"groups": sorted(groups.items(), key=lambda kv: -kv[1])}
    for region in ("layer", "other"):
        out[f"saved_{region}"] = sum(n for n, r in saved.values() if r == region)
        out[f"retained_{region}"] = sum(row[0] for row in rows if row[-1] == region)
        out[f"retained_{region}_fp32"] = sum(row[0] for row in rows if row[-1] == region and row[2] == torch.float32)
    del terms
    return out


def activation_bytes(config: Path | str = FULL, overrides: list[str] = (), layers: int | None = 1,
                     batch_size: int = 1, modes=MODES, device: str = "meta", frozen_world: bool = False
                     ) -> dict[str, dict]:
    """``measure`` per activation-checkpointing mode (a fresh model for each: checkpointing is applied in place).

    ``frozen_world``: Stage II (World and codec frozen, the adaptation objective) instead of Stage I's joint loss.
    """
    out = {}
    for mode in modes:
        model = build(config, overrides, layers, device)
        if frozen_world:
            for part in (model.world, model.codec):
                if part is not None:
                    part.requires_grad_(False)
        apply_activation_checkpointing(model, mode)
        with cpu_attention_on_meta(device):
            out[mode] = measure(model, *clip(model, batch_size, device), "adaptation" if frozen_world else "flow")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(FULL), help="model config (default: the paper's)")
    parser.add_argument("--layers", type=int, default=1, help="World and Action layers")
    parser.add_argument("--batch", type=int, default=1, help="clips")
    parser.add_argument("--device", default="meta", choices=["meta", "cpu"])
    parser.add_argument("--top", type=int, default=12, help="largest retained groups to list (mode off)")
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args()
    results = activation_bytes(args.config, args.overrides, args.layers, args.batch, device=args.device)
    print(f"{Path(args.config).name}, {args.layers} World + {args.layers} Action layer(s), {args.batch} clip(s), "
          f"device {args.device}, bf16 blocks, model.loss joint path; MB = MiB = 2**20 bytes, text 16 tokens")
    print(f"{'AC mode':<10} {'layers: saved':>14} {'retained':>9} {'of it fp32':>11}   "
          f"{'other: saved':>13} {'retained':>9}")
    for mode, r in results.items():
        print(f"{mode:<10} {r['saved_layer'] / MB:>14.1f} {r['retained_layer'] / MB:>9.1f} "
              f"{r['retained_layer_fp32'] / MB:>11.1f}   {r['saved_other'] / MB:>13.1f} {r['retained_other'] / MB:>9.1f}")
    print("layers: storages made inside the World and Action blocks (scale with the layer count); other: embeddings, "
          "heads, codec, loss (once per micro-batch)")
    print("\nlargest retained groups with AC off (region, op, dtype, shape: MB):")
    for (region, op, dtype, shape), nbytes in results["off"]["groups"][:args.top]:
        print(f"  {region:<6} {op:<28} {dtype:<9} {str(list(shape)):<24} {nbytes / MB:8.1f}")


if __name__ == "__main__":
    main()
