"""Load pretrained Wan2.2 weights from a local directory into the World Expert.

Accepted layouts (safetensors only; pickled ``.pth``/``.bin`` checkpoints are refused):

- the official Wan2.2 release (``diffusion_pytorch_model*.safetensors`` with its index),
  keys such as ``blocks.0.self_attn.q.weight``; the World Expert uses these names, so they
  map one to one under the ``world.`` prefix;
- the diffusers layout (a ``WanTransformer3DModel`` directory, or a pipeline directory
  with a ``transformer/`` folder), keys such as ``blocks.0.attn1.to_q.weight``, renamed here.

Either may be one file or shards with a ``*.safetensors.index.json``. Tensors are handed to
``copy`` one at a time as :class:`StoredTensor` (``safe_open``'s lazy slice), so a sharded
model reads only its own rows of each tensor from the file (``LoadReport.bytes_read``
counts what was read) and no rank reads the whole checkpoint. Checkpoint keys with no place
in the model are reported by name; backbone parameters the checkpoint lacks, and checkpoint
keys that should have had a place (an extra block, say), are errors (unless ``strict=False``);
image-conditioning keys of other Wan checkpoints are only reported. A shape mismatch is an error naming the key.

New streams are initialised from the pretrained RGB path: the heat stream's patch
embedding and head are copies of Wan's (its latents are Wan VAE latents of rendered
heatmaps); the afd stream's likewise when the codec latent has the VAE's width (the paper
configuration), otherwise they keep their fresh initialisation; the stream embeddings
start at zero. The Action Expert and the codec are not part of Wan and stay freshly
initialised.
"""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors import safe_open
from torch import nn

log = logging.getLogger(__name__)

# diffusers name -> official Wan2.2 name (inverse of diffusers' conversion script).
DIFFUSERS_TO_OFFICIAL: list[tuple[str, str]] = [
    (r"^condition_embedder\.time_embedder\.linear_1\.", "time_embedding.0."),
    (r"^condition_embedder\.time_embedder\.linear_2\.", "time_embedding.2."),
    (r"^condition_embedder\.text_embedder\.linear_1\.", "text_embedding.0."),
    (r"^condition_embedder\.text_embedder\.linear_2\.", "text_embedding.2."),
    (r"^condition_embedder\.time_proj\.", "time_projection.1."),
    (r"^scale_shift_table$", "head.modulation"),
    (r"^proj_out\.", "head.head."),
    (r"^(blocks\.\d+)\.scale_shift_table$", r"\1.modulation"),
    (r"^(blocks\.\d+)\.ffn\.net\.0\.proj\.", r"\1.ffn.0."),
    (r"^(blocks\.\d+)\.ffn\.net\.2\.", r"\1.ffn.2."),
    (r"^(blocks\.\d+)\.norm2\.", r"\1.norm3."),  # diffusers norm2 = the affine cross-attention norm
    (r"^(blocks\.\d+)\.attn1\.to_out\.0\.", r"\1.self_attn.o."),
    (r"^(blocks\.\d+)\.attn2\.to_out\.0\.", r"\1.cross_attn.o."),
    (r"^(blocks\.\d+)\.attn1\.to_([qkv])\.", r"\1.self_attn.\2."),
    (r"^(blocks\.\d+)\.attn2\.to_([qkv])\.", r"\1.cross_attn.\2."),
    (r"^(blocks\.\d+)\.attn1\.norm_([qk])\.", r"\1.self_attn.norm_\2."),
    (r"^(blocks\.\d+)\.attn2\.norm_([qk])\.", r"\1.cross_attn.norm_\2."),
    (r"^patch_embedding\.", "patch_embedding."),
]

# Parts of other Wan checkpoints (image-to-video image embedder and its cross-attention
# keys) that the TI2V World does not have: skipped and reported, never an error.
SKIPPABLE = re.compile(r"^(img_emb\.|condition_embedder\.image_embedder\.)|\.(k_img|v_img|norm_k_img|add_k_proj|"
                       r"add_v_proj|norm_added_k)\.")

STREAM_COPIES = [("heat_patch_embedding", "patch_embedding"), ("heat_head", "head"),
                 ("afd_patch_embedding", "patch_embedding"), ("afd_head", "head")]


class WeightLoadError(RuntimeError):
    """Pretrained weights cannot be loaded as asked."""


@dataclass
class LoadReport:
    layout: str
    files: list[str]
    loaded: list[str] = field(default_factory=list)  # model parameter names that were filled
    unmapped: list[str] = field(default_factory=list)  # checkpoint keys with no place in the model
    missing: list[str] = field(default_factory=list)  # backbone parameters the checkpoint lacks
    initialised: dict[str, str] = field(default_factory=dict)  # new stream parameter -> how
    bytes_read: int = 0  # tensor bytes read from the files (a sharded model reads only its own rows)


class StoredTensor:
    """A tensor in a safetensors file, read when asked: whole, or a range of its rows (first dimension)."""

    def __init__(self, handle, key: str, report: LoadReport):
        self._slice, self._report = handle.get_slice(key), report
        self.shape = tuple(self._slice.get_shape())

    def rows(self, start: int, stop: int) -> torch.Tensor:
        tensor = self._slice[start:stop]
        self._report.bytes_read += tensor.numel() * tensor.element_size()
        return tensor

    def read(self) -> torch.Tensor:
        if not self.shape:  # a 0-d tensor has no rows
            tensor = self._slice[...]
            self._report.bytes_read += tensor.element_size()
            return tensor
        return self.rows(0, self.shape[0])


def as_tensor(source: torch.Tensor | StoredTensor) -> torch.Tensor:
    """``source`` itself, or a stored tensor read whole."""
    return source.read() if isinstance(source, StoredTensor) else source


def resolve_files(path: str | Path) -> list[Path]:
    """The safetensors files of a Wan2.2 checkpoint at ``path`` (a file, a model or a pipeline directory)."""
    path = Path(path)
    if not path.exists():
        raise WeightLoadError(f"Wan2.2 weights not found: {path} does not exist")
    if path.is_file():
        if path.suffix != ".safetensors":
            raise WeightLoadError(f"{path} is not a .safetensors file; only safetensors weights are loaded")
        return [path]
    indexes = sorted(path.glob("*.safetensors.index.json"))
    if len(indexes) > 1:
        raise WeightLoadError(f"several safetensors indexes in {path}: {[i.name for i in indexes]}; pass one file")
    if indexes:
        weight_map = json.loads(indexes[0].read_text())["weight_map"]
        files = [path / name for name in sorted(set(weight_map.values()))]
        absent = [f.name for f in files if not f.is_file()]
        if absent:
            raise WeightLoadError(f"{indexes[0]} lists shards that are missing: {absent}")
        return files
    singles = sorted(path.glob("*.safetensors"))
    if len(singles) == 1:
        return singles
    if len(singles) > 1:
        raise WeightLoadError(f"several .safetensors files but no index in {path}: {[s.name for s in singles]}")
    if (path / "transformer").is_dir():
        return resolve_files(path / "transformer")
    pickled = sorted(p.name for p in path.iterdir() if p.suffix in (".pth", ".pt", ".bin", ".ckpt"))
    hint = f" (found pickled checkpoints {pickled}, which are never loaded; convert them to safetensors)" if pickled else ""
    raise WeightLoadError(f"no safetensors weights in {path}{hint}")


def detect_layout(keys: list[str]) -> str:
    if any(k.startswith("condition_embedder.") or ".attn1." in k for k in keys):
        return "diffusers"
    if any(k.startswith("time_embedding.") or ".self_attn." in k for k in keys):
        return "official"
    raise WeightLoadError(
        "unrecognised key layout: expected official Wan2.2 keys (e.g. blocks.0.self_attn.q.weight) or diffusers "
        f"keys (e.g. blocks.0.attn1.to_q.weight); the checkpoint starts with {sorted(keys)[:5]}"
    )


def official_name(key: str, layout: str) -> str | None:
    """The official Wan2.2 name of a checkpoint key, or None if it has no counterpart."""
    if layout == "official":
        return key
    for pattern, replacement in DIFFUSERS_TO_OFFICIAL:
        if re.search(pattern, key):
            return re.sub(pattern, replacement, key)
    return None


def checkpoint_layout(files: list[Path]) -> str:
    """'official' or 'diffusers', from the keys of every file (headers only, no tensor is read)."""
    keys = []
    for file in files:
        with safe_open(str(file), framework="pt", device="cpu") as f:
            keys.extend(f.keys())
    return detect_layout(keys)


def iter_wan_tensors(path: str | Path) -> Iterator[tuple[str, str | None, torch.Tensor]]:
    """Yield (checkpoint key, official name or None, tensor) one tensor at a time, in file order."""
    files = resolve_files(path)
    yield from _iter_tensors(files, checkpoint_layout(files))


def _iter_tensors(files: list[Path], layout: str) -> Iterator[tuple[str, str | None, torch.Tensor]]:
    for file in files:
        with safe_open(str(file), framework="pt", device="cpu") as f:
            for key in f.keys():
                yield key, official_name(key, layout), f.get_tensor(key)


def _iter_stored(files: list[Path], layout: str, report: LoadReport) -> Iterator[tuple[str, str | None, StoredTensor]]:
    for file in files:
        with safe_open(str(file), framework="pt", device="cpu") as f:
            for key in f.keys():
                yield key, official_name(key, layout), StoredTensor(f, key, report)


def _check_shapes(files: list[Path], layout: str, params: dict, backbone: set, prefix: str) -> None:
    """Compare every checkpoint shape with the model's before anything is copied (headers only)."""
    wrong = []
    for file in files:
        with safe_open(str(file), framework="pt", device="cpu") as f:
            for key in f.keys():
                name = official_name(key, layout)
                if name in backbone:
                    shape = tuple(f.get_slice(key).get_shape())
                    if shape != tuple(params[name].shape):
                        wrong.append(f"{key} -> {prefix}{name}: checkpoint {shape}, model {tuple(params[name].shape)}")
    if wrong:
        raise WeightLoadError(f"shape mismatch for {len(wrong)} tensors (is the model config the checkpoint's?): "
                              + "; ".join(wrong[:10]))


def plain_copy(param: torch.Tensor, source: torch.Tensor | StoredTensor) -> None:
    param.copy_(as_tensor(source).to(param.dtype))


def backbone_names(model: nn.Module) -> set[str]:
    """The parameters a strict Wan2.2 load fills from the checkpoint (every World parameter but the new streams')."""
    world = getattr(model, "world", model)
    prefix = "world." if world is not model else ""
    return {prefix + n for n, _ in world.named_parameters() if not n.startswith(("afd_", "heat_"))}


@torch.no_grad()
def load_wan_weights(model: nn.Module, path: str | Path, strict: bool = True,
                     copy: Callable[[torch.Tensor, torch.Tensor | StoredTensor], None] = plain_copy) -> LoadReport:
    """Load Wan2.2 weights into ``model.world`` (an AffordanceWAM) or ``model`` (a WorldExpert).

    ``copy(param, source)`` writes ``source`` (a :class:`StoredTensor` from the checkpoint, or a
    tensor of the model for the streams initialised from the RGB path) into ``param``."""
    world = getattr(model, "world", model)
    prefix = "world." if world is not model else ""
    params = dict(world.named_parameters())
    backbone = {n for n in params if not n.startswith(("afd_", "heat_"))}
    files = resolve_files(path)
    report = LoadReport(layout=checkpoint_layout(files), files=[str(f) for f in files])
    _check_shapes(files, report.layout, params, backbone, prefix)
    for key, name, stored in _iter_stored(files, report.layout, report):
        if name is None or name not in backbone:
            report.unmapped.append(key)
            continue
        copy(params[name], stored)
        report.loaded.append(prefix + name)
    loaded = set(report.loaded)
    report.missing = sorted(prefix + n for n in backbone if prefix + n not in loaded)
    if report.missing and strict:
        raise WeightLoadError(f"the checkpoint at {path} lacks {len(report.missing)} backbone parameters: "
                              f"{report.missing[:10]}{' ...' if len(report.missing) > 10 else ''}")
    unexpected = [k for k in report.unmapped if not SKIPPABLE.search(k)]
    if unexpected and strict:
        raise WeightLoadError(f"the checkpoint at {path} has {len(unexpected)} keys with no place in the World Expert "
                              f"(a different model config?): {unexpected[:10]}{' ...' if len(unexpected) > 10 else ''}")
    if report.unmapped:
        log.warning("%d checkpoint keys have no place in the World Expert and were skipped: %s",
                    len(report.unmapped), report.unmapped)
    _init_streams_from_rgb(world, prefix, report, copy)
    return report


def _init_streams_from_rgb(world: nn.Module, prefix: str, report: LoadReport, copy) -> None:
    for target, source in STREAM_COPIES:
        if not hasattr(world, target):
            continue
        dst, src = dict(getattr(world, target).named_parameters()), dict(getattr(world, source).named_parameters())
        if all(dst[k].shape == src[k].shape for k in dst):
            for k in dst:
                copy(dst[k], src[k])
            report.initialised[prefix + target] = f"copied from {prefix}{source}"
        else:
            report.initialised[prefix + target] = "fresh initialisation (its width differs from the RGB path)"
    for name in ("afd_embedding", "heat_embedding"):
        if hasattr(world, name):
            param = getattr(world, name)
            copy(param, torch.zeros(param.shape))
            report.initialised[prefix + name] = "zeros"
