"""Micro-batches: collated where the samples are read, kept in their stored dtypes, made float32 on the device.

:func:`collate_host` stacks the samples of one micro-batch (in the DataLoader worker that read
them): latents and text stay float16 when stored so, affordance fields stay uint8, so a batch
crosses the worker queue, pinned memory and the host-to-device copy at half or a quarter of
its float32 size. Where the samples of one batch differ in dtype (a data set mixing uint8 and
float16 fields) that entry is made float32 on the host. Text is padded to the longest in the
batch, with ``text_mask`` (False on padding); :func:`bucket_text` then pads it further to one of a few
lengths (``data.text_buckets``) so that compiled blocks see static shapes.

**Per-sample labels survive.** A micro-batch may mix sources, and samples of one batch may differ in
what they carry, so nothing a sample has is dropped: ``meta`` (its source, instruction, episode,
``afd_valid``, ...) and ``__key__`` become per-sample lists; a tensor that only some samples have
(``afd``/``heat`` under ``data.affordance_optional``) is stacked with zeros in the others' rows and a
bool ``has_<name>`` [B] says which rows are real. Where the batch has fields, ``afd_valid`` [B, T]
(bool, per future frame: the frame has an annotated field; a sample whose meta does not say is taken
as annotated where it has fields) and ``afd_weight`` [B] (float: 1 where the clip has at least one
annotated frame, else 0) are derived from them: the model's afd, heat and reconstruction losses weigh
each sample by ``afd_weight`` (docs/data.md#interaction-annotations), so a clip without a valid
interaction annotation, or without fields at all, trains no affordance stream. Where a sample's layout pads
the action (meta ``action_valid``, data/layout.py), ``action_valid`` [B, d_A] (float, 0 on padding) lets the action
loss ignore those dimensions.

:class:`DeviceCopy` issues the copy to the device at once (``non_blocking``; on CUDA on a side
stream, so the next micro-batch moves while the current one computes) and :meth:`DeviceCopy.take`
waits for it and converts on the device: uint8 fields to ``x / 255`` and every other floating
entry to float32, which gives exactly the values of decoding to float32 on the host.
"""

from __future__ import annotations

from contextlib import nullcontext

import torch

_copy_streams: dict = {}


def as_float32(name: str, tensor: torch.Tensor) -> torch.Tensor:
    """A stored entry as the model reads it: uint8 affordance fields / 255, floats as float32, masks unchanged."""
    if tensor.dtype == torch.bool:
        return tensor
    if tensor.dtype == torch.uint8:
        if name != "afd":
            raise ValueError(f"'{name}' is uint8; only the affordance fields ('afd') may be stored so")
        return tensor.float() / 255
    return tensor.float()


LABELS = ("meta", "__key__")  # per-sample entries that are not tensors, kept as lists


def collate_host(samples: list[dict]) -> dict:
    """One micro-batch of ``samples`` (see the module docstring): stacked tensors, padded text with its mask,
    per-sample label lists and the affordance validity entries."""
    names = list(dict.fromkeys(k for s in samples for k, v in s.items() if isinstance(v, torch.Tensor)))
    batch = {}
    for name in names:
        present = [name in s for s in samples]
        template = next(s[name] for s in samples if name in s)
        parts = [s[name] if name in s else torch.zeros_like(template) for s in samples]
        if len({p.dtype for p in parts}) > 1:
            parts = [as_float32(name, p) for p in parts]
        if name == "text":
            if not all(present):
                raise ValueError("every sample needs 'text'")
            longest = max(p.shape[0] for p in parts)
            text = parts[0].new_zeros(len(parts), longest, parts[0].shape[1])
            mask = torch.zeros(len(parts), longest, dtype=torch.bool)
            for i, p in enumerate(parts):
                text[i, : p.shape[0]] = p
                mask[i, : p.shape[0]] = True
            batch["text"], batch["text_mask"] = text, mask
            continue
        batch[name] = torch.stack(parts)
        if not all(present):
            batch[f"has_{name}"] = torch.tensor(present)
    for label in LABELS:
        if any(label in s for s in samples):
            batch[label] = [s.get(label) for s in samples]
    if "afd" in batch:
        batch["afd_valid"] = afd_valid(samples, batch["afd"].shape[1])
        batch["afd_weight"] = batch["afd_valid"].any(dim=1).float()
    if "action" in batch and any("action_valid" in (s.get("meta") or {}) for s in samples):
        batch["action_valid"] = action_valid(samples, batch["action"].shape[-1])
    return batch


def action_valid(samples: list[dict], dims: int) -> torch.Tensor:
    """[B, d_A] float: 1 on the action dimensions a sample's layout fills, 0 on its padding (a sample whose meta does
    not say: every dimension)."""
    rows = [(s.get("meta") or {}).get("action_valid") or [True] * dims for s in samples]
    if any(len(r) != dims for r in rows):
        raise ValueError(f"a sample's meta action_valid does not have the action's {dims} entries")
    return torch.tensor(rows, dtype=torch.float32)


def afd_valid(samples: list[dict], frames: int) -> torch.Tensor:
    """[B, T] bool: per sample and future frame, whether that frame's field is annotated (see the module docstring)."""
    rows = []
    for s in samples:
        declared = (s.get("meta") or {}).get("afd_valid")
        if "afd" not in s:
            rows.append([False] * frames)
        elif declared is None:
            rows.append([True] * frames)
        elif len(declared) != frames:
            raise ValueError(f"sample {s.get('__key__')}: meta afd_valid has {len(declared)} entries for {frames} "
                             f"fields")
        else:
            rows.append([bool(v) for v in declared])
    return torch.tensor(rows, dtype=torch.bool)


class DeviceCopy:
    """A host batch on its way to ``device``: the copy starts now, :meth:`take` returns the float32 batch."""

    def __init__(self, host: dict[str, torch.Tensor], device):
        self.device = torch.device(device)
        self.stream = None
        if self.device.type == "cuda":
            key = self.device.index if self.device.index is not None else torch.cuda.current_device()
            self.stream = _copy_streams.setdefault(key, torch.cuda.Stream(self.device))
        with torch.cuda.stream(self.stream) if self.stream is not None else nullcontext():
            self.moved = {k: v.to(self.device, non_blocking=True) if isinstance(v, torch.Tensor) else v
                          for k, v in host.items()}

    def take(self) -> dict[str, torch.Tensor]:
        if self.stream is not None:  # the compute stream waits for the copy; the memory stays valid for it
            current = torch.cuda.current_stream(self.device)
            current.wait_stream(self.stream)
            for tensor in self.moved.values():
                if isinstance(tensor, torch.Tensor):
                    tensor.record_stream(current)
        return {k: as_float32(k, v) if isinstance(v, torch.Tensor) else v for k, v in self.moved.items()}


DEFAULT_TEXT_BUCKETS = (32, 64, 128, 256, 512)


def text_buckets(cfg) -> tuple[int, ...]:
    """The text lengths of a run (``data.text_buckets``; with ``dist.compile`` and none given, DEFAULT_TEXT_BUCKETS),
    capped at ``model.max_text_tokens`` (always the last bucket); () = no bucketing."""
    buckets = tuple(cfg.data.text_buckets) or (DEFAULT_TEXT_BUCKETS if cfg.dist.compile else ())
    if not buckets:
        return ()
    cap = cfg.model.max_text_tokens
    return tuple(sorted({min(b, cap) for b in buckets} | {cap}))


def bucket_text(batch: dict, buckets: tuple[int, ...]) -> dict:
    """Pad 'text' [B, L, D] with zeros and 'text_mask' [B, L] with False (made all True if absent) to the smallest
    bucket >= L, so compiled blocks see a few static shapes; masked keys leave the attention unchanged. Lengths
    are host-known shapes: no sync. Unchanged without buckets or when L is a bucket."""
    if not buckets or "text" not in batch:
        return batch
    text = batch["text"]
    length = text.shape[1]
    target = next((b for b in buckets if b >= length), length)
    mask = batch.get("text_mask")
    if mask is None:
        mask = torch.ones(text.shape[:2], dtype=torch.bool, device=text.device)
    if target == length:
        return {**batch, "text_mask": mask}
    return {**batch, "text": torch.nn.functional.pad(text, (0, 0, 0, target - length)),
            "text_mask": torch.nn.functional.pad(mask, (0, target - length), value=False)}


def collate(samples: list[dict], device) -> dict[str, torch.Tensor]:
    """:func:`collate_host` then the float32 batch on ``device`` (for fixed sample sets such as validation)."""
    return DeviceCopy(collate_host(samples), device).take()
