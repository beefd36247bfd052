"""Parallelisation applied from outside the model, in torchtitan's order: AC -> compile -> FSDP2.

``parallelize(model, env, cfg)`` takes an AffordanceWAM built on the meta device and
- converts the World blocks' linear layers to torchao float8 training (``dist.float8``, GPU only);
- applies activation checkpointing to every World and Action block (``off``, ``full``, or
  ``selective``: matmul and attention outputs are kept, norms, activations and modulation
  are recomputed), with the composable API so parameter names do not change;
- compiles each block (``dist.compile``; CUDA or CPU/inductor, ``fullgraph``), the checkpointing then inside
  the compiled forward (:func:`apply_compile`);
- shards with FSDP2 ``fully_shard``: each World block, each run of ``dist.action_unit_blocks``
  Action blocks (kept gathered from forward to backward with ``dist.action_reshard_after_forward=false``),
  the embedding groups, the time embeddings and output heads (kept in fp32, as Wan computes them), the
  codec (fp32), then the root, all with MixedPrecisionPolicy(param bf16, reduce fp32) by
  default and ``dist.reshard_after_forward``.
``materialise(model, env, seed)`` then allocates the local shards and initialises them one
module at a time from full-size CPU copies, so the values equal a single-process model's
for every world size and no rank ever holds the whole model. ``load_pretrained`` streams
Wan2.2 weights tensor by tensor into the shards.
"""

from __future__ import annotations

import logging
import warnings
from functools import partial
from typing import NamedTuple

import torch
from torch import nn
from torch.distributed._composable import checkpoint as composable_checkpoint
from torch.distributed.fsdp import FSDPModule, MixedPrecisionPolicy, fully_shard, register_fsdp_forward_method
from torch.distributed.tensor import DTensor, distribute_tensor
from torch.distributed.tensor._utils import compute_local_shape_and_global_offset
from torch.utils.checkpoint import CheckpointPolicy, create_selective_checkpoint_contexts

from awam_dist.config import ConfigError, DistConfig
from awam_dist.distributed.env import DistEnv
from awam_dist.model.awam import AffordanceWAM
from awam_dist.model.weights import StoredTensor, load_wan_weights

log = logging.getLogger(__name__)
# FSDP2 warns whenever a unit returns a view; the model never modifies a unit's output in place.
warnings.filterwarnings("ignore", message="FSDP2-wrapped module .* returned a view tensor")

DTYPES = {"bf16": torch.bfloat16, "fp32": torch.float32}

# Ops whose outputs selective activation checkpointing keeps; everything else is recomputed.
_SAVED_OPS = {
    torch.ops.aten.mm.default,
    torch.ops.aten.addmm.default,
    torch.ops.aten.bmm.default,
    torch.ops.aten.convolution.default,
    torch.ops.aten._scaled_dot_product_flash_attention.default,
    torch.ops.aten._scaled_dot_product_efficient_attention.default,
    torch.ops.aten._scaled_dot_product_cudnn_attention.default,
    torch.ops.aten._scaled_dot_product_flash_attention_for_cpu.default,
}


def _selective_policy(ctx, op, *args, **kwargs):
    return CheckpointPolicy.MUST_SAVE if op in _SAVED_OPS else CheckpointPolicy.PREFER_RECOMPUTE


def blocks(model: AffordanceWAM) -> list[nn.Module]:
    """The transformer blocks: every World block, then every Action block."""
    return list(model.world.blocks) + (list(model.action.blocks) if model.action is not None else [])


def _context_fn(mode: str):
    return partial(create_selective_checkpoint_contexts, _selective_policy) if mode == "selective" else None


def apply_activation_checkpointing(model: AffordanceWAM, mode: str) -> None:
    """Hook-based (composable) checkpointing of every block, for eager blocks; compiled blocks checkpoint inside
    their compiled forward instead (:func:`apply_compile`)."""
    if mode == "off":
        return
    for block in blocks(model):
        composable_checkpoint(block, context_fn=_context_fn(mode))


# Compiled graphs per block forward: text-length buckets x (grad / no grad) x (World / Action reads) x batch sizes.
COMPILE_CACHE_LIMIT = 64


def apply_compile(model: AffordanceWAM, checkpointing: str = "off") -> None:
    """``torch.compile(fullgraph=True)`` of each block's forward, in place (parameter names do not change), on CUDA
    and on the CPU (inductor), with the block's activation checkpointing inside the compiled function.

    torchtitan's order: checkpointing -> compile -> FSDP2. The forward becomes
    ``torch.compile(checkpoint(forward))`` (``torch.utils.checkpoint``, non-reentrant, with the
    selective policy's context for ``selective``), which dynamo traces as one graph with the
    recomputation inside, instead of hook-based checkpointing around a compiled call; FSDP2's
    hooks stay outside, on the module, as ``fully_shard`` later installs them. Shapes are static
    (``dynamic=False``): text lengths come in a few buckets (data.text_buckets), each compiled once.
    """
    torch._dynamo.config.cache_size_limit = max(torch._dynamo.config.cache_size_limit, COMPILE_CACHE_LIMIT)
    for block in blocks(model):
        forward = block.forward
        if checkpointing != "off":
            forward = partial(torch.utils.checkpoint.checkpoint, forward, use_reentrant=False,
                              context_fn=_context_fn(checkpointing) or torch.utils.checkpoint.noop_context_fn)
        block.forward = torch.compile(forward, fullgraph=True, dynamic=False)


def action_block_groups(model: AffordanceWAM, blocks_per_unit: int = 1) -> list[list[nn.Module]]:
    """The Action blocks in runs of ``blocks_per_unit`` consecutive blocks (0: one run of all), one FSDP2 unit each."""
    action = list(model.action.blocks) if model.action is not None else []
    size = blocks_per_unit or len(action) or 1
    return [action[i:i + size] for i in range(0, len(action), size)]


class FSDPGroup(NamedTuple):
    """One FSDP2 unit below the root: the modules sharded together, whether it computes in fp32, and whether it
    frees its gathered parameters after forward."""

    modules: list[nn.Module]
    in_fp32: bool
    reshard_after_forward: bool


def fsdp_groups(model: AffordanceWAM, cfg: DistConfig | None = None) -> list[FSDPGroup]:
    """The FSDP2 units below the root for ``cfg`` (None: DistConfig's defaults): ``dist.action_unit_blocks``
    consecutive Action blocks per unit, kept gathered from forward to backward with
    ``dist.action_reshard_after_forward=false``; every unit follows ``dist.reshard_after_forward``."""
    cfg = cfg or DistConfig()
    reshard = cfg.reshard_after_forward
    world = model.world
    groups = [FSDPGroup([block], False, reshard) for block in world.blocks]
    embed = [world.patch_embedding, world.text_embedding]
    heads = [world.head]
    for stream in world.streams[1:]:
        patch_embedding, head = world.stream_modules(stream)
        embed.append(patch_embedding)
        heads.append(head)
    groups += [FSDPGroup(embed, False, reshard),
               FSDPGroup([world.time_embedding, world.time_projection], True, reshard),
               FSDPGroup(heads, True, reshard)]
    if model.action is not None:
        a = model.action
        groups += [FSDPGroup(run, False, reshard and cfg.action_reshard_after_forward)
                   for run in action_block_groups(model, cfg.action_unit_blocks)]
        groups += [FSDPGroup([a.action_embedding, a.state_embedding, a.text_embedding], False, reshard),
                   FSDPGroup([a.time_embedding, a.time_projection, a.head], True, reshard)]
    if model.codec is not None:
        groups.append(FSDPGroup([model.codec], True, reshard))
    return groups


def fsdp_units(model: AffordanceWAM) -> list[tuple[FSDPModule, str]]:
    """Every FSDP2 unit of a parallelised model (one module per unit, the root last) with the part it belongs to
    ('world', 'action' or 'codec'; the root holds World parameters)."""
    units = []
    for part in ("world", "action", "codec"):
        seen = set()
        for module in (getattr(model, part) or nn.Module()).modules():
            if isinstance(module, FSDPModule) and id(module._get_fsdp_state()) not in seen:
                seen.add(id(module._get_fsdp_state()))
                units.append((module, part))
    return units + [(model, "world")]


def apply_fsdp(model: AffordanceWAM, env: DistEnv, cfg: DistConfig) -> None:
    reduce_dtype = DTYPES[cfg.reduce_dtype]
    # Inputs are not cast: the model keeps its residual stream, timesteps and targets in fp32 and
    # casts to each layer's weight dtype itself.
    compute = MixedPrecisionPolicy(DTYPES[cfg.param_dtype], reduce_dtype, cast_forward_inputs=False)
    fp32 = MixedPrecisionPolicy(torch.float32, reduce_dtype, cast_forward_inputs=False)
    mesh = env.mesh if cfg.mesh == "hsdp" else env.shard_mesh
    groups = fsdp_groups(model, cfg)
    for group in groups:
        fully_shard(group.modules if len(group.modules) > 1 else group.modules[0], mesh=mesh,
                    mp_policy=fp32 if group.in_fp32 else compute, reshard_after_forward=group.reshard_after_forward)
    if model.action is not None:
        log.info("FSDP2: %d units and the root; the Action blocks in %d unit(s)%s", len(groups),
                 len(action_block_groups(model, cfg.action_unit_blocks)),
                 "" if cfg.action_reshard_after_forward else ", kept gathered from forward to backward")
    fully_shard(model, mesh=mesh, mp_policy=compute, reshard_after_forward=cfg.reshard_after_forward)
    # Entry points besides forward (= the objectives). Each reshards the root's own parameters when it returns, so
    # a method that uses them after calling one of these must itself be one (pytorch's register_fsdp_forward_method).
    for method in ("velocities", "world_features", "world_reads", "predict_world", "encode_text"):
        register_fsdp_forward_method(model, method)
    for block in blocks(model):  # the text keys/values that inference and predicted Worlds compute once
        register_fsdp_forward_method(block, "text_kv")
    if model.codec is not None:
        register_fsdp_forward_method(model.codec, "decode")


def float8_filter(module: nn.Module, fqn: str) -> bool:
    """The linear layers ``dist.float8`` converts: those of the World blocks with both sizes divisible by 16 (float8
    matmul tiles). The Action Expert (1024 wide), embeddings, heads and the codec stay in bf16/fp32."""
    return (fqn.startswith("world.blocks.") and isinstance(module, nn.Linear)
            and module.in_features % 16 == 0 and module.out_features % 16 == 0)


def apply_float8(model: AffordanceWAM, device: torch.device) -> int:
    """torchao float8 training (torchtitan's recipe: dynamic tensorwise scaling, FSDP2 float8 all-gather) for the
    World blocks' linear layers, before compile and FSDP2; returns how many were converted. GPU only: float8
    matmuls need an H100-class CUDA device, so a CPU run is refused here (and at config load with
    ``dist.device=cpu``). After every optimiser step the engine precomputes the float8 scales for the next
    all-gather (``precompute_float8_dynamic_scale_for_fsdp``)."""
    if device.type != "cuda":
        raise ConfigError(f"dist.float8=true needs a CUDA GPU with float8 matmuls (H100 or newer); this run is on "
                          f"{device.type} (set dist.float8=false)")
    try:
        from torchao.float8 import Float8LinearConfig, convert_to_float8_training
    except ImportError as exc:
        raise ConfigError(f"dist.float8=true needs torchao (pip install torchao): {exc}") from None
    convert_to_float8_training(model, config=Float8LinearConfig(enable_fsdp_float8_all_gather=True),
                               module_filter_fn=float8_filter)
    return sum(type(m).__name__ == "Float8Linear" for m in model.modules())


def parallelize(model: AffordanceWAM, env: DistEnv, cfg: DistConfig) -> AffordanceWAM:
    """float8 (``dist.float8``), AC, then compile (with the AC inside the compiled block), then FSDP2, in place;
    returns the model."""
    if cfg.float8:
        log.info("dist.float8: %d World linear layers in float8", apply_float8(model, env.device))
    if cfg.compile:
        apply_compile(model, cfg.activation_checkpointing)
    else:
        apply_activation_checkpointing(model, cfg.activation_checkpointing)
    apply_fsdp(model, env, cfg)
    return model


def copy_into_shard(param: torch.Tensor, full: torch.Tensor | StoredTensor) -> None:
    """Copy a full-size tensor into a parameter, keeping only this rank's shard if it is a DTensor.

    A tensor still in its file (:class:`StoredTensor`) is read only where this rank's shard lies:
    FSDP2 shards dimension 0, so that is a range of rows.
    """
    with torch.no_grad():
        if isinstance(full, StoredTensor):
            rows = _local_rows(param, full.shape)
            if rows is None:
                full = full.read()
            else:
                param.to_local().copy_(full.rows(*rows).to(param.dtype))
                return
        if isinstance(param, DTensor):
            if isinstance(full, DTensor):  # already laid out the same way (e.g. another parameter of the model)
                param.to_local().copy_(full.to_local())
                return
            full = distribute_tensor(full.to(param.device, param.dtype), param.device_mesh, param.placements,
                                     src_data_rank=None)  # every rank holds `full`: slicing needs no communication
            param.to_local().copy_(full.to_local())
        else:
            param.copy_(full)


def _local_rows(param: torch.Tensor, shape: tuple[int, ...]) -> tuple[int, int] | None:
    """The rows [start, stop) of a full tensor of ``shape`` that make this rank's shard of ``param``, or None when
    the shard is not a block of whole rows (or ``param`` is not sharded)."""
    if not isinstance(param, DTensor) or not shape or tuple(param.shape) != tuple(shape):
        return None
    local_shape, offset = compute_local_shape_and_global_offset(shape, param.device_mesh, param.placements)
    if tuple(local_shape[1:]) != tuple(shape[1:]) or any(offset[1:]):
        return None
    return offset[0], offset[0] + local_shape[0]


def _stand_in(module: nn.Module) -> nn.Module:
    """A shallow copy of ``module`` as its own class (not FSDP2's subclass); it shares the children."""
    cls = next(c for c in type(module).__mro__ if not issubclass(c, FSDPModule))
    stand_in = cls.__new__(cls)
    stand_in.__dict__.update(module.__dict__)
    return stand_in


def materialise(model: AffordanceWAM, device: torch.device, seed: int, skip: set[str] = frozenset()) -> None:
    """Allocate the (sharded) parameters on ``device`` and initialise them, one module at a time.

    Each module's own parameters are initialised full-size on the CPU in a stand-in copy of the
    module (seeded by the module's name, see ``AffordanceWAM.init_weights``), then each rank keeps
    its shard. The largest temporary is one parameter (176 MB for a full-size FFN matrix).
    Modules whose parameters are all in ``skip`` (those pretrained weights will fill) are only
    allocated.
    """
    model.to_empty(device=device)
    for name, module in model.named_modules():
        own = dict(module.named_parameters(recurse=False))
        if not own or all(f"{name}.{k}" in skip for k in own):
            continue
        stand_in = _stand_in(module)
        stand_in._parameters = {k: nn.Parameter(torch.empty(p.shape, dtype=torch.float32), requires_grad=False)
                                for k, p in own.items()}
        model.init_parameters(name, stand_in, seed)
        for k, p in own.items():
            copy_into_shard(p, stand_in._parameters[k].data)
    for name, module in model.named_modules():  # buffers (the codec's measured scale): each module resets its own
        if next(module.buffers(recurse=False), None) is None:
            continue
        if not hasattr(module, "reset_buffers"):
            raise RuntimeError(f"materialise does not know how to initialise the buffers of {name or 'the model'} "
                               f"(give {type(module).__name__} a reset_buffers method)")
        module.reset_buffers()


def load_pretrained(model: AffordanceWAM, path: str):
    """Stream Wan2.2 weights into the (sharded) World, one tensor at a time, each rank reading its own rows;
    returns the LoadReport."""
    report = load_wan_weights(model, path, copy=copy_into_shard)
    log.info("loaded %d Wan2.2 tensors (%s layout) from %s, %.1f MiB read by this rank; initialised: %s",
             len(report.loaded), report.layout, path, report.bytes_read / 2**20, report.initialised)
    return report
