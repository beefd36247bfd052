"""The Action Expert's read probe (awam_dist/eval/action_reads.py): masses that are a softmax's, a hook that changes
nothing by itself, and a swap that changes the chunk only where the batch's clips differ."""

import numpy as np
import torch

import awam_dist.model.wan as wan
from awam_dist.data.batches import collate
from awam_dist.eval.action_reads import Recorder, action_spans, probe, sample_chunks, swapped
from awam_dist.infer.sampler import SamplerConfig, generate
from awam_dist.shapes import world_stream_tokens
from tests.conftest import random_model

FAST = SamplerConfig(world_steps=2, action_steps=2, refine_steps=2)


def samples_of(model, batch: int, seed: int = 0) -> list[dict]:
    example = model.example_batch(batch, generator=torch.Generator().manual_seed(seed))
    return [{"rgb": example["rgb"][i], "text": example["text"][i], "state": example["state"][i]} for i in range(batch)]


def test_masses_are_shares_of_every_action_block_and_the_spans_are_the_read_streams():
    model = random_model().eval()
    lengths = world_stream_tokens(model.cfg)
    spans = action_spans(model)
    assert spans == {"rgb": (0, lengths["rgb"]), "afd": (lengths["rgb"], lengths["rgb"] + lengths["afd"])}
    result = probe(model, FAST, samples_of(model, 3))
    assert list(result["chunks"]) == ["as is", "rgb", "afd", "all", "neighbour"]
    assert np.array_equal(result["chunks"]["neighbour"], np.roll(result["chunks"]["as is"], 1, axis=0))
    assert sorted(result["mass"]) == list(range(len(model.action.blocks)))
    for shares in result["mass"].values():
        assert set(shares) == {"rgb", "afd", "action"}
        assert abs(sum(shares.values()) - 1) < 1e-5
    uniform = result["uniform"]
    assert abs(sum(uniform.values()) - 1) < 1e-9 and uniform["action"] > 0
    assert abs(uniform["afd"] / uniform["rgb"] - lengths["afd"] / lengths["rgb"]) < 1e-9


def test_the_hook_changes_nothing_and_is_removed():
    model = random_model().eval()
    samples = samples_of(model, 2)
    original = wan.action_attention
    plain = sample_chunks(model, FAST, samples, Recorder(action_spans(model)))
    assert wan.action_attention is original and not any(b._forward_pre_hooks for b in model.action.blocks)
    part = collate(samples, "cpu")
    with torch.no_grad():
        out = generate(model, part["rgb"][:, :, :model.cfg.history_slots], part["text"], part.get("text_mask"),
                       part["state"], FAST, torch.Generator("cpu").manual_seed(0))
    torch.testing.assert_close(torch.from_numpy(plain), out.action.float(), atol=1e-6, rtol=0)


def test_swapped_takes_the_span_from_the_next_clip_and_leaves_the_rest():
    world = torch.arange(3 * 2 * 7 * 4, dtype=torch.float32).reshape(3, 2, 7, 4)
    out = swapped(world, (2, 5))
    assert torch.equal(out[:, :, :2], world[:, :, :2]) and torch.equal(out[:, :, 5:], world[:, :, 5:])
    assert torch.equal(out[1, :, 2:5], world[0, :, 2:5]) and torch.equal(out[0, :, 2:5], world[2, :, 2:5])


def test_a_swap_moves_the_chunk_of_a_batch_of_two_and_not_of_one():
    model = random_model().eval()
    spans = action_spans(model)
    two = samples_of(model, 2)
    for stream in [*spans, "all"]:
        as_is = sample_chunks(model, FAST, two, Recorder(spans), batch=2)
        assert abs(sample_chunks(model, FAST, two, Recorder(spans, swap=stream), batch=2) - as_is).max() > 1e-4, stream
        alone = sample_chunks(model, FAST, two, Recorder(spans), batch=1)
        torch.testing.assert_close(torch.from_numpy(sample_chunks(model, FAST, two, Recorder(spans, swap=stream),
                                                                  batch=1)), torch.from_numpy(alone), atol=0, rtol=0)
