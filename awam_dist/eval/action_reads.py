"""What the Action Expert takes from the World's streams: attention mass per stream and the chunk's dependence on them.

Two measures on stored clips, through the policy's own sampler (every call of every Action block, joint phase and
refinement alike):

- **Mass**: per Action block, the share of the action queries' softmax that lands on each key stream it may read
  (RGB, afd, heat with the ``heat_to_action`` ablation, and its own action tokens), beside the share a uniform
  read would give (the stream's share of the keys).
- **Dependence**: the chunk sampled again with one stream's keys and values, as the Action reads them, taken from
  another clip of the batch (rolled by one in a shuffled order, so mostly another episode or task), the World itself
  unchanged; and with all of them at once (``all``: the Action reads the other clip's World, keeps its own state
  and text). The change of the chunk (mean squared difference to the unperturbed chunk, normalised action units)
  and of its error against the recorded chunk say how much of the chunk depends on that stream's content; the
  other clip's own chunk (``neighbour``) is the scale: the change if the chunk followed the World alone.

The World never reads the action, and the noise is drawn from the same generator state for every condition, so
the conditions are paired clip by clip. The hook replaces ``awam_dist.model.wan.action_attention`` for the duration
of a :func:`recording` block only; the model code knows nothing of it.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field

import numpy as np
import torch
from tqdm import tqdm

import awam_dist.model.wan as wan
from awam_dist.data.batches import collate
from awam_dist.infer.sampler import SamplerConfig, generate
from awam_dist.model.joint import ORDER
from awam_dist.shapes import world_stream_tokens


@dataclass
class Recorder:
    """Per Action block, the summed attention mass per key stream and the number of query rows summed."""

    spans: dict[str, tuple[int, int]]  # World stream -> [start, end) of the keys the action reads
    swap: str | None = None  # the World stream whose keys/values come from another clip of the batch, or "all"
    layer: int = 0
    mass: dict[int, dict[str, float]] = field(default_factory=dict)
    rows: dict[int, int] = field(default_factory=dict)
    keys: dict[str, int] = field(default_factory=dict)  # keys per stream, as the attention saw them

    def record(self, q: torch.Tensor, keys: torch.Tensor, n_world: int) -> None:
        weights = torch.softmax((q.float() @ keys.float().transpose(-1, -2)) * q.shape[-1] ** -0.5, dim=-1)
        per_key = weights.sum(dim=(0, 1, 2))  # [L_keys]: summed over batch, heads and action queries
        layer = self.mass.setdefault(self.layer, {})
        for stream, (start, end) in self.spans.items():
            layer[stream] = layer.get(stream, 0.0) + float(per_key[start:end].sum())
        layer["action"] = layer.get("action", 0.0) + float(per_key[n_world:].sum())
        self.rows[self.layer] = self.rows.get(self.layer, 0) + int(weights.shape[0] * weights.shape[1] * q.shape[2])
        self.keys = {s: end - start for s, (start, end) in self.spans.items()} | {"action": keys.shape[2] - n_world}

    def shares(self) -> dict[int, dict[str, float]]:
        return {layer: {s: m / self.rows[layer] for s, m in streams.items()} for layer, streams in self.mass.items()}

    def uniform(self) -> dict[str, float]:
        """Each stream's share of the keys: the mass a read blind to content would give it."""
        return {s: n / sum(self.keys.values()) for s, n in self.keys.items()}


def action_spans(model) -> dict[str, tuple[int, int]]:
    """The key spans of the World streams the Action reads: the first ``layout.action_keys`` World tokens, in
    :data:`ORDER`."""
    lengths, read = world_stream_tokens(model.cfg), model.world.layout.action_keys
    spans, start = {}, 0
    for stream in ORDER[:-1]:
        end = min(start + lengths.get(stream, 0), read)
        if end > start:
            spans[stream] = (start, end)
        start += lengths.get(stream, 0)
    return spans


def swapped(world: torch.Tensor, span: tuple[int, int]) -> torch.Tensor:
    """``world`` [B, H, L, D] with the tokens of ``span`` taken from the next clip of the batch."""
    start, end = span
    return torch.cat([world[:, :, :start], world[:, :, start:end].roll(1, dims=0), world[:, :, end:]], dim=2)


@contextlib.contextmanager
def recording(model, recorder: Recorder):
    """Within the block, every Action attention of ``model`` reports to ``recorder`` (and reads the swapped stream,
    if it names one). Action blocks announce themselves through forward pre-hooks."""
    original = wan.action_attention

    def probed(q, k, v, world_k, world_v):
        if recorder.swap is not None:
            span = (0, world_k.shape[2]) if recorder.swap == "all" else recorder.spans[recorder.swap]
            world_k, world_v = swapped(world_k, span), swapped(world_v, span)
        recorder.record(q, torch.cat([world_k, k], dim=2), world_k.shape[2])
        return original(q, k, v, world_k, world_v)

    def announce(index):
        def hook(module, args):
            recorder.layer = index
        return hook

    hooks = [block.register_forward_pre_hook(announce(i)) for i, block in enumerate(model.action.blocks)]
    wan.action_attention = probed
    try:
        yield recorder
    finally:
        wan.action_attention = original
        for hook in hooks:
            hook.remove()


def sample_chunks(model, sampler: SamplerConfig, samples: list[dict], recorder: Recorder, seed: int = 0,
                  batch: int = 8, progress: bool = False) -> np.ndarray:
    """Normalised chunks [N, chunk, action_dim] of ``samples`` under ``recorder``; batch b's noise from ``seed + b``."""
    chunks = []
    h = model.cfg.history_slots
    starts = range(0, len(samples), batch)
    with recording(model, recorder), torch.no_grad():
        for b, start in enumerate(tqdm(starts, desc=f"swap {recorder.swap or 'none'}", unit="batch",
                                       disable=not progress)):
            part = collate([{k: v for k, v in s.items() if k in ("rgb", "text", "state")}
                            for s in samples[start:start + batch]], "cpu")
            out = generate(model, part["rgb"][:, :, :h], part["text"], part.get("text_mask"), part["state"], sampler,
                           torch.Generator("cpu").manual_seed(seed + b))
            chunks.append(out.action.float().numpy())
    return np.concatenate(chunks)


def probe(model, sampler: SamplerConfig, samples: list[dict], seed: int = 0, batch: int = 8,
          progress: bool = False) -> dict:
    """Mass per Action block and stream, and for each World stream the Action reads (and for all of them), the chunks
    with that stream swapped: ``{"spans", "mass": {layer: {stream: share}}, "uniform": {stream: share}, "chunks":
    {condition: [N, ...]}}`` (condition ``"as is"``, a swapped stream, ``"all"``, or ``"neighbour"``: the chunk of the
    clip the swaps read from). ``samples`` should be shuffled so that neighbours differ, and a batch needs two clips
    for a swap to change anything."""
    spans = action_spans(model)
    recorder = Recorder(spans)
    chunks = {"as is": sample_chunks(model, sampler, samples, recorder, seed, batch, progress)}
    for stream in [*spans, *(["all"] if len(spans) > 1 else [])]:
        chunks[stream] = sample_chunks(model, sampler, samples, Recorder(spans, swap=stream), seed, batch, progress)
    chunks["neighbour"] = np.concatenate([np.roll(chunks["as is"][start:start + batch], 1, axis=0)
                                          for start in range(0, len(samples), batch)])
    return {"spans": spans, "mass": recorder.shares(), "uniform": recorder.uniform(), "chunks": chunks}
