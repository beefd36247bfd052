"""torch.compile in torchtitan's order (activation checkpointing -> compile -> FSDP2) on CPU ranks (inductor):
compiled blocks train like eager ones; text is padded to a few bucket lengths so compiled shapes stay static."""

from __future__ import annotations

import pytest
import torch

from awam_dist.config import load_config
from awam_dist.data.batches import DEFAULT_TEXT_BUCKETS, bucket_text, text_buckets
from tests.launch import TOY, final_params, launch, max_difference, metrics

# The smallest run that trains both experts: 1 step of 1 human + 1 robot micro-batch, 1 sample per rank, fp32.
ONE_STEP = ("train.steps=1", "checkpoint.every=1", "optim.warmup_steps=0", "dist.param_dtype=fp32",
            "train.micro_batch_size=1")


@pytest.mark.slow
def test_two_ranks_with_compiled_checkpointed_blocks_equal_eager(tmp_path):
    launch(2, tmp_path / "eager", *ONE_STEP)
    launch(2, tmp_path / "compiled", *ONE_STEP, "dist.compile=true", "dist.activation_checkpointing=selective",
           timeout=600)
    eager, compiled = metrics(tmp_path / "eager")[-1], metrics(tmp_path / "compiled")[-1]
    for key in ("loss", "loss_rgb", "loss_action", "grad_norm"):
        assert compiled[key] == pytest.approx(eager[key], rel=1e-5), key
    assert max_difference(final_params(tmp_path / "eager"), final_params(tmp_path / "compiled")) < 1e-6


def test_text_is_padded_to_the_smallest_bucket_and_masked():
    text = torch.randn(2, 5, 3)
    mask = torch.tensor([[True] * 5, [True] * 3 + [False] * 2])
    out = bucket_text({"text": text, "text_mask": mask, "rgb": torch.zeros(1)}, (4, 8, 16))
    assert out["text"].shape == (2, 8, 3) and torch.equal(out["text"][:, :5], text) and not out["text"][:, 5:].any()
    assert out["text_mask"].tolist() == [[True] * 5 + [False] * 3, [True] * 3 + [False] * 5]
    assert bucket_text({"text": text}, (5,))["text_mask"].all()  # a bucket length: unchanged, mask made
    assert bucket_text({"text": text}, ())["text"] is text


def test_buckets_come_from_the_config_and_stop_at_the_longest_text():
    assert text_buckets(load_config(TOY)) == ()
    cfg = load_config(TOY, ["dist.compile=true"])
    assert text_buckets(cfg) == tuple(sorted({min(b, cfg.model.max_text_tokens) for b in DEFAULT_TEXT_BUCKETS}
                                             | {cfg.model.max_text_tokens}))
    assert text_buckets(load_config(TOY, ["data.text_buckets=[8,1000]", "model.max_text_tokens=64"])) == (8, 64)


def test_padded_text_gives_the_same_velocities():
    from tests.conftest import random_model

    model = random_model().eval()
    x = model.example_inputs(2, generator=torch.Generator().manual_seed(0), text_tokens=5)
    padded = bucket_text({"text": x["text"], "text_mask": x["text_mask"]}, (16,))
    with torch.no_grad():
        a = model.velocities(**x)
        b = model.velocities(**{**x, **padded})
    for name in a:
        torch.testing.assert_close(a[name], b[name], atol=1e-5, rtol=1e-5)


def test_float8_is_refused_on_the_cpu_at_config_load_and_at_engine_setup():
    from awam_dist.config import ConfigError
    from awam_dist.distributed.parallelize import apply_float8
    from awam_dist.model.awam import AffordanceWAM

    with pytest.raises(ConfigError, match="dist.float8=true needs a CUDA GPU"):
        load_config(TOY, ["dist.float8=true", "dist.device=cpu"])
    cfg = load_config(TOY, ["dist.float8=true", "dist.device=auto"])  # auto: decided where the engine starts
    with torch.device("meta"):
        model = AffordanceWAM(cfg.model)
    with pytest.raises(ConfigError, match="dist.float8=true needs a CUDA GPU"):
        apply_float8(model, torch.device("cpu"))


def test_float8_converts_the_world_blocks_linear_layers_only():
    pytest.importorskip("torchao")
    from torchao.float8 import convert_to_float8_training

    from awam_dist.distributed.parallelize import float8_filter
    from awam_dist.model.awam import AffordanceWAM

    with torch.device("meta"):
        model = AffordanceWAM(load_config(TOY).model)
    names = [n for n, _ in model.named_parameters()]
    convert_to_float8_training(model, module_filter_fn=float8_filter)  # module swaps only: fine on the meta device
    converted = [n for n, m in model.named_modules() if type(m).__name__ == "Float8Linear"]
    assert converted and all(n.startswith("world.blocks.") for n in converted)
    assert len(converted) == 10 * len(model.world.blocks)  # q/k/v/o twice, the FFN's two
    assert [n for n, _ in model.named_parameters()] == names  # checkpoints keep their keys
