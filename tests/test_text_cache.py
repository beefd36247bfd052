"""Inference's text work done once (issue 14): the text embeddings and every block's cross-attention keys/values
are computed once per chunk (and kept across chunks by a TextCache) and give exactly the chunk of recomputing them."""

from __future__ import annotations

import pytest
import torch

from awam_dist.infer.sampler import SamplerConfig, TextCache, generate
from tests.conftest import random_model

FAST = SamplerConfig(world_steps=3, action_steps=3, refine_steps=2)


def inputs(model, batch: int = 2, seed: int = 0, tokens: int = 5) -> dict:
    example = model.example_batch(batch, generator=torch.Generator().manual_seed(seed), text_tokens=tokens)
    mask = example["text_mask"].clone()
    mask[1, -2:] = False  # a padded row: the mask travels with the encoded text
    return {"history": example["rgb"][:, :, : model.cfg.history_slots], "text": example["text"], "text_mask": mask,
            "state": example["state"]}


def run(model, x, **kwargs):
    return generate(model, **x, cfg=FAST, generator=torch.Generator().manual_seed(3), **kwargs)


@pytest.mark.parametrize("overrides", [[], ["model.streams.independent_pipeline=true"]])
def test_text_computed_once_gives_the_chunk_of_recomputing_it(overrides):
    model = random_model(*overrides).eval()
    x = inputs(model)
    once, every = run(model, x), run(model, x, reuse_text=False)
    assert torch.equal(once.action, every.action) and torch.equal(once.action_before_refinement,
                                                                  every.action_before_refinement)
    for name, value in once.world.items():
        assert torch.equal(value, every.world[name]), name


def test_text_embeddings_run_once_per_chunk_and_not_at_all_for_a_cached_instruction():
    model = random_model().eval()
    x = inputs(model)
    calls = []
    hooks = [m.register_forward_hook(lambda *a: calls.append(1)) for m in
             (model.world.text_embedding, model.action.text_embedding, model.world.blocks[0].cross_attn.k)]
    run(model, x, reuse_text=False)
    every = len(calls)
    calls.clear()
    run(model, x)
    assert len(calls) == 3 < every  # once each: World embedding, Action embedding, block 0's text keys
    cache = TextCache()
    calls.clear()
    first = run(model, x, text_cache=cache)
    second = run(model, x, text_cache=cache)  # the same tensor: found by identity
    third = run(model, {**x, "text": x["text"].clone()}, text_cache=cache)  # equal values: found by content
    assert len(calls) == 3 and (cache.hits, cache.misses) == (2, 1)
    assert torch.equal(first.action, second.action) and torch.equal(first.action, third.action)
    for h in hooks:
        h.remove()


def test_the_cache_is_not_used_for_other_text_or_changed_weights():
    model = random_model().eval()
    x = inputs(model)
    cache = TextCache(size=1)
    base = run(model, x, text_cache=cache)
    other = {**x, "text": x["text"] + 1}
    assert not torch.equal(run(model, other, text_cache=cache).action, base.action)
    assert cache.misses == 2
    with torch.no_grad():
        model.world.blocks[0].cross_attn.k.weight.mul_(2)  # an in-place update (an optimiser step)
    changed = run(model, x, text_cache=cache)
    assert cache.misses == 3 and torch.equal(changed.action, run(model, x).action)
