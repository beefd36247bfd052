"""Inference (awam_dist/infer/sampler.py): the cached refinement is exact, the history comes back unchanged,
a seed fixes the actions, and every mode runs in fp32 and bf16."""

from __future__ import annotations

import pytest
import torch

from awam_dist.infer.sampler import ActionScale, SamplerConfig, generate, padded_schedule, refine
from tests.conftest import random_model

FAST = SamplerConfig(world_steps=3, action_steps=3, refine_steps=4)


def inputs(model, batch: int = 2, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    example = model.example_batch(batch, generator=g)
    return {"history": example["rgb"][:, :, : model.cfg.history_slots], "text": example["text"],
            "text_mask": example.get("text_mask"), "state": example["state"]}


def test_refinement_with_the_cached_world_equals_recomputing_it():
    model = random_model().eval()
    x = inputs(model)
    out = generate(model, **x, cfg=FAST, generator=torch.Generator().manual_seed(1))
    args = (model, out.world, x["history"], x["text"], x["text_mask"], x["state"], out.action_before_refinement, FAST)
    with torch.no_grad():
        cached = refine(*args, generator=torch.Generator().manual_seed(5), cache=True)
        recomputed = refine(*args, generator=torch.Generator().manual_seed(5), cache=False)
    torch.testing.assert_close(cached, recomputed, atol=1e-5, rtol=0)
    assert not torch.equal(cached, out.action_before_refinement)  # the refinement did something


def test_the_cache_is_computed_once_per_refinement():
    model = random_model().eval()
    x = inputs(model)
    out = generate(model, **x, cfg=FAST, generator=torch.Generator().manual_seed(1))
    calls = []
    hook = model.world.register_forward_hook(lambda *a: calls.append(1))
    with torch.no_grad():
        refine(model, out.world, x["history"], x["text"], x["text_mask"], x["state"], out.action, FAST,
               torch.Generator().manual_seed(0), cache=True)
        once = len(calls)
        refine(model, out.world, x["history"], x["text"], x["text_mask"], x["state"], out.action, FAST,
               torch.Generator().manual_seed(0), cache=False)
    hook.remove()
    assert once == 1 and len(calls) - once == FAST.refine_steps


def test_history_comes_back_unchanged_and_shapes_hold():
    model = random_model().eval()
    x = inputs(model, batch=3)
    out = generate(model, **x, cfg=FAST, generator=torch.Generator().manual_seed(0))
    cfg = model.cfg
    assert torch.equal(out.rgb[:, :, : cfg.history_slots], x["history"])
    assert out.rgb.shape == (3, cfg.latent_channels, cfg.history_slots + cfg.future_slots, cfg.latent_height,
                             cfg.latent_width)
    assert out.action.shape == (3, cfg.action.chunk, cfg.action.action_dim)
    assert out.fields.shape == (3, cfg.future_slots * cfg.frames_per_slot, cfg.image_height, cfg.image_width)
    assert 0 <= out.fields.min() and out.fields.max() <= 1
    assert all(torch.isfinite(v).all() for v in (out.action, *out.world.values()))


def test_the_same_seed_gives_the_same_actions():
    model = random_model().eval()
    x = inputs(model)
    first = generate(model, **x, cfg=FAST, generator=torch.Generator().manual_seed(7)).action
    again = generate(model, **x, cfg=FAST, generator=torch.Generator().manual_seed(7)).action
    other = generate(model, **x, cfg=FAST, generator=torch.Generator().manual_seed(8)).action
    assert torch.equal(first, again) and not torch.equal(first, other)


@pytest.mark.parametrize("overrides", [["model.streams.independent_pipeline=true"], ["model.streams.late_fusion=true"],
                                       ["model.streams.afd=false", "model.streams.heat=false"]])
def test_every_ablation_generates_and_its_cache_is_exact(overrides):
    model = random_model(*overrides).eval()
    x = inputs(model)
    cached = generate(model, **x, cfg=FAST, generator=torch.Generator().manual_seed(2), cache=True)
    recomputed = generate(model, **x, cfg=FAST, generator=torch.Generator().manual_seed(2), cache=False)
    torch.testing.assert_close(cached.action, recomputed.action, atol=1e-5, rtol=0)
    assert (cached.fields is None) == ("model.streams.afd=false" in overrides)


def test_uneven_step_counts_hold_the_faster_expert_at_zero():
    taus = padded_schedule(3, 5, 1.0)
    assert taus.tolist() == pytest.approx([1.0, 2 / 3, 1 / 3, 0.0, 0.0, 0.0])
    model = random_model().eval()
    out = generate(model, **inputs(model), cfg=SamplerConfig(world_steps=2, action_steps=4, refine_steps=2),
                   generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(out.action).all()


def test_bf16_runs_and_stays_close_to_fp32():
    model = random_model().eval()
    x = inputs(model)
    fp32 = generate(model, **x, cfg=FAST, generator=torch.Generator().manual_seed(4))
    bf16 = generate(model.to(torch.bfloat16), **x, cfg=FAST, generator=torch.Generator().manual_seed(4))
    assert bf16.action.dtype == torch.float32 and torch.isfinite(bf16.action).all()
    assert (bf16.action - fp32.action).abs().max() < 0.1 * fp32.action.abs().max()
    assert torch.equal(bf16.rgb[:, :, :2], x["history"])


def test_actions_are_denormalised_with_the_data_set_statistics():
    from awam_dist.data.stats import Normalizer

    cfg = random_model().cfg
    moments = {"mean": [1.0] * 7, "std": [2.0] * 6 + [0.0]}
    stats = {"metaworld": {"action": moments, "state": moments}}
    scale = ActionScale(*Normalizer(stats, cfg).moments()["action"])
    out = scale(torch.ones(1, 12, 7))
    assert out[0, 0].tolist() == [3.0] * 6 + [2.0]  # a constant dimension keeps std 1, as on load
    with pytest.raises(ValueError, match="name one"):
        Normalizer({**stats, "other": stats["metaworld"]}, cfg).moments()
    with pytest.raises(ValueError, match="no normalisation statistics"):
        Normalizer(stats, cfg).moments("calvin")


def test_bad_sampler_settings_are_named():
    model = random_model().eval()
    with pytest.raises(ValueError, match="refine_strength"):
        generate(model, **inputs(model), cfg=SamplerConfig(refine_strength=0.0),
                 generator=torch.Generator().manual_seed(0))


def test_action_noise_scales_the_noise_the_chunk_starts_from():
    from dataclasses import replace

    model = random_model().eval()
    x = inputs(model)
    velocities, starts, out = model.velocities, {}, {}
    for scale in (1.0, 0.5, 0.0):
        def first_action(*args, scale=scale, **kwargs):  # the chunk of the first joint step: where it starts
            starts.setdefault(scale, kwargs["action"].clone())
            return velocities(*args, **kwargs)

        model.velocities = first_action
        out[scale] = generate(model, **x, cfg=replace(FAST, action_noise=scale),
                              generator=torch.Generator().manual_seed(3))
    model.velocities = velocities
    torch.testing.assert_close(starts[0.5], 0.5 * starts[1.0])  # the same draws, scaled
    assert torch.count_nonzero(starts[0.0]) == 0 and torch.count_nonzero(starts[1.0]) == starts[1.0].numel()
    assert not torch.equal(out[0.0].action, out[1.0].action) and torch.isfinite(out[0.0].action).all()
    with pytest.raises(ValueError, match="action_noise"):
        SamplerConfig(action_noise=1.5).check()
