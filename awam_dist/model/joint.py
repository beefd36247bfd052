"""Masked Joint Self-Attention: who attends to whom, and the mask-free way to compute it.

The rule (docs/design.md#masked-joint-self-attention), declared once in :func:`attends`:
RGB and afd tokens attend to RGB and afd; heat tokens attend to RGB, afd and heat; action
tokens attend to RGB, afd and action (plus heat with the ``heat_to_action`` ablation). A
stream the model lacks drops out of every set: without the afd stream (the "w/o Scalar
Affordance" ablation) heat tokens attend to RGB and heat and action tokens to RGB and action.
World tokens never attend to action tokens, so the World computes the same thing with or
without the Action Expert.

The model never builds the mask. With tokens ordered [RGB, afd | heat] it runs
(a) RGB+afd queries over RGB+afd keys, (b) heat queries over all World keys, and
(c) action queries over [the World keys they may read, action keys] in one softmax.
:func:`attention_layout` derives those runs and key counts from :func:`attends`; the World, the
Action Expert's reads and the FLOP count (train/flops.py) all take them from there.
Each is a plain unmasked ``scaled_dot_product_attention`` (flash-eligible on GPU), and the
result equals masked attention over the whole sequence. :func:`joint_attention_mask` and
:func:`dense_masked_attention` are that dense reference, used by the tests and benchmarks.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

ORDER = ("rgb", "afd", "heat", "action")


def attends(heat_to_action: bool = False, streams=ORDER) -> dict[str, set[str]]:
    """For each query stream of ``streams`` (those the model has), the key streams it attends to."""
    rules = {
        "rgb": {"rgb", "afd"},
        "afd": {"rgb", "afd"},
        "heat": {"rgb", "afd", "heat"},
        "action": {"rgb", "afd", "action"} | ({"heat"} if heat_to_action else set()),
    }
    present = set(streams)
    return {query: keys & present for query, keys in rules.items() if query in present}


class AttentionLayout(NamedTuple):
    """Where the rule of :func:`attends` puts the keys, for the mask-free attention and everything that counts it.

    ``world_groups``: runs of World query tokens (in :data:`ORDER`) that read the same keys, each
    ``(query_start, query_end, keys)``: its queries read the first ``keys`` World tokens. ``action_keys``: the
    number of World tokens (from the start) that the action reads, before its own. ``world_tokens``: all of them.
    """

    world_groups: tuple[tuple[int, int, int], ...]
    action_keys: int
    world_tokens: int


def attention_layout(lengths: dict[str, int], heat_to_action: bool = False) -> AttentionLayout:
    """The :class:`AttentionLayout` of World streams of ``lengths`` tokens (a stream of 0 or absent: the model lacks
    it), derived from :func:`attends`. Every stream must read a prefix of the World's [RGB, afd, heat] (a run of
    plain SDPAs can compute nothing else), the World never the action, and the action itself."""
    world = [s for s in ORDER if s != "action" and lengths.get(s, 0)]
    rules = attends(heat_to_action, [*world, "action"])
    starts = dict(zip(world, [sum(lengths[s] for s in world[:i]) for i in range(len(world))], strict=True))

    def prefix(query: str) -> int:
        keys = [s for s in world if s in rules[query]]
        if keys != world[:len(keys)]:
            raise ValueError(f"the attention rule lets {query} read {keys}, not a prefix of the World's {world}: the "
                             "mask-free attention (model/joint.py) computes prefixes only")
        return sum(lengths[s] for s in keys)

    groups = []
    for stream in world:
        if "action" in rules[stream]:
            raise ValueError(f"the attention rule lets {stream} read the action: the World must not depend on it")
        start, keys = starts[stream], prefix(stream)
        if groups and groups[-1][2] == keys:  # the same keys as the previous stream: one SDPA for both
            groups[-1] = (groups[-1][0], start + lengths[stream], keys)
        else:
            groups.append((start, start + lengths[stream], keys))
    if "action" not in rules["action"]:
        raise ValueError("the attention rule must let the action read its own tokens (model/joint.py)")
    return AttentionLayout(tuple(groups), prefix("action"), sum(lengths[s] for s in world))


def joint_attention_mask(lengths: dict[str, int], heat_to_action: bool = False) -> torch.Tensor:
    """Dense boolean mask [L, L] (True = may attend) over streams concatenated in :data:`ORDER`."""
    streams = [s for s in ORDER if lengths.get(s, 0)]
    rules = attends(heat_to_action, streams)
    owner = torch.cat([torch.full((lengths[s],), i) for i, s in enumerate(streams)])
    allowed = torch.tensor([[k in rules[q] for k in streams] for q in streams])
    return allowed[owner][:, owner]


def dense_masked_attention(q, k, v, mask: torch.Tensor) -> torch.Tensor:
    """Reference: one SDPA over the whole joint sequence with the boolean mask."""
    return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)


def world_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                    groups: tuple[tuple[int, int, int], ...] | None) -> torch.Tensor:
    """(a) and (b). q/k/v [B, H, L_world, D] ordered [RGB, afd, heat]; ``groups`` the layout's ``world_groups``
    (None: every query reads every key)."""
    if groups is None or len(groups) == 1 and groups[0][2] == k.shape[2]:
        return F.scaled_dot_product_attention(q, k, v)
    return torch.cat([F.scaled_dot_product_attention(q[:, :, start:end], k[:, :, :keys], v[:, :, :keys])
                      for start, end, keys in groups], dim=2)


def action_attention(q, k, v, world_k: torch.Tensor, world_v: torch.Tensor) -> torch.Tensor:
    """(c). Action q/k/v [B, H, L_action, D] over [world_k, k] in one softmax.

    ``world_k``/``world_v`` are the keys/values the action may read (RGB+afd of the same
    layer, or all World keys with the heat-to-action ablation).
    """
    return F.scaled_dot_product_attention(q, torch.cat([world_k, k], dim=2), torch.cat([world_v, v], dim=2))


def joint_layer(world_block, action_block, world: dict, action: dict, lengths: dict[str, int],
                heat_to_action: bool = False, dense: bool = False):
    """One World block and one Action block side by side, for the dense-reference tests and benchmarks.

    ``world``/``action`` hold each block's inputs: x, time (wan.TimeSegments), context, text_mask, rope. With
    ``dense`` the two token sets are concatenated and attend in one masked SDPA; otherwise
    the model's decomposition runs. Returns the blocks' outputs (world x, action x).
    """
    (wq, wk, wv), wmod = world_block.attention_inputs(world["x"], world["time"], world["rope"])
    (aq, ak, av), amod = action_block.attention_inputs(action["x"], action["time"], action["rope"])
    n_world = wq.shape[2]
    if dense:
        mask = joint_attention_mask({**lengths, "action": aq.shape[2]}, heat_to_action).to(wq.device)
        out = dense_masked_attention(torch.cat([wq, aq], 2), torch.cat([wk, ak], 2), torch.cat([wv, av], 2), mask)
        world_attn, action_attn = out[:, :, :n_world], out[:, :, n_world:]
    else:
        layout = attention_layout(lengths, heat_to_action)
        world_attn = world_attention(wq, wk, wv, layout.world_groups)
        read = layout.action_keys
        action_attn = action_attention(aq, ak, av, wk[:, :, :read], wv[:, :, :read])
    return (world_block.finish(world["x"], world_attn, wmod, world["context"], world["text_mask"]),
            action_block.finish(action["x"], action_attn, amod, action["context"], action["text_mask"]))
