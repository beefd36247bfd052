"""The FLOPs model (awam_dist/train/flops.py) against PyTorch's FlopCounterMode on the meta device, at full width."""

from __future__ import annotations

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from awam_dist.config import load_config
from awam_dist.train.flops import (action_block_flops, action_forward_flops, micro_batch_flops, validation_flops,
                                   world_block_flops, world_forward_flops)
from tests.conftest import CONFIGS


def counted_flops(cfg) -> tuple[dict[str, int], int]:
    """FLOPs per module of one joint forward of ``cfg``'s model on 2 robot clips, counted on the meta device, and
    the text length."""
    from awam_dist.model.awam import AffordanceWAM

    with torch.device("meta"):  # nothing is computed: the counter reads shapes
        model = AffordanceWAM(cfg)
        batch = model.example_batch(2, robot=True)
        noise = model.draw_noise(2)
    counter = FlopCounterMode(display=False)
    with counter:
        model(batch, noise=noise, action_path="joint", lambda_action=1.0)
    return {name: sum(ops.values()) for name, ops in counter.get_flop_counts().items()}, batch["text"].shape[1]


@pytest.mark.parametrize("overrides", [[], ["model.streams.heat_to_action=true"], ["model.streams.heat=false"]])
def test_block_flops_match_the_counted_matmuls_and_attention(overrides):
    cfg = load_config(CONFIGS / "model" / "awam_5b.yaml",
                      ["model.world.num_layers=1", "model.action.num_layers=1", *overrides]).model
    counted, text = counted_flops(cfg)
    assert counted["AffordanceWAM.world.blocks.0"] == pytest.approx(2 * world_block_flops(cfg, text), rel=1e-3)
    assert counted["AffordanceWAM.action.blocks.0"] == pytest.approx(2 * action_block_flops(cfg, text), rel=1e-3)
    # the whole experts: embeddings, time embeddings and heads are left out (a few per cent at one layer)
    assert counted["AffordanceWAM.world"] == pytest.approx(2 * world_forward_flops(cfg, text), rel=0.05)
    assert counted["AffordanceWAM.action"] == pytest.approx(2 * action_forward_flops(cfg, text), rel=0.05)


def test_micro_batch_flops_count_each_pass():
    cfg = load_config(CONFIGS / "model" / "toy.yaml").model
    world, action = world_forward_flops(cfg, 8), action_forward_flops(cfg, 8)
    assert micro_batch_flops(cfg, "world", 8, 2) == 2 * 3 * world
    assert micro_batch_flops(cfg, "joint", 8, 2) == 2 * (3 * world + 3 * action)
    assert micro_batch_flops(cfg, "fixed-predicted", 8, 2, 2, 4) == 2 * (4 * world + 3 * action) + 2 * 4 * world
    assert micro_batch_flops(cfg, "stage2", 8, 4, 1, 4, world_trained=False) == 4 * (world + 3 * action) + 4 * world
    assert micro_batch_flops(cfg, "codec", 8, 2) == 0


def test_late_fusion_flops_count_one_world_reading_block():
    cfg = load_config(CONFIGS / "model" / "awam_5b.yaml", ["model.world.num_layers=2", "model.action.num_layers=2",
                                                           "model.streams.late_fusion=true"]).model
    counted, text = counted_flops(cfg)
    reading, alone = action_block_flops(cfg, text), action_block_flops(cfg, text, reads_world=False)
    assert alone < reading
    assert counted["AffordanceWAM.action.blocks.0"] == pytest.approx(2 * alone, rel=1e-3)
    assert counted["AffordanceWAM.action.blocks.1"] == pytest.approx(2 * reading, rel=1e-3)
    assert counted["AffordanceWAM.action"] == pytest.approx(2 * action_forward_flops(cfg, text), rel=0.05)


def test_validation_flops_are_the_validators_forward():
    """A validation clip costs one joint forward without gradient (train/validation.py): the World and, for a robot
    clip, loss.action_samples Action Expert draws."""
    cfg = load_config(CONFIGS / "model" / "awam_5b.yaml", ["model.world.num_layers=1", "model.action.num_layers=1",
                                                           "model.loss.action_samples=2"]).model
    counted, text = counted_flops(cfg)
    assert counted["AffordanceWAM.world"] + counted["AffordanceWAM.action"] == pytest.approx(
        validation_flops(cfg, text, 0, 2), rel=0.05)
    assert validation_flops(cfg, text, 3, 0) == 3 * world_forward_flops(cfg, text)


def test_val_budget_weighs_a_validation_against_the_training_between_two(capsys):
    """tools/val_budget.py: in the World-only warmup an update is 2 micro-batches of 4 clips at 3 World forwards
    each; its largest corpus is the one whose validation takes log.val_time_budget of an interval."""
    import math
    import re

    from tools.val_budget import interval_flops, main

    overrides = ["train.steps=1500", "schedule.calibration_steps=500", "log.val_every=500"]
    cfg = load_config(CONFIGS / "stage1_paper.yaml", overrides)
    world = world_forward_flops(cfg.model, 64)
    fewest, mean = interval_flops(cfg, 64)
    assert fewest == pytest.approx(500 * 2 * 4 * 3 * world) and mean == pytest.approx(fewest)
    main(["--config", str(CONFIGS / "stage1_paper.yaml"), "--text-tokens", "64", *overrides])
    corpus = float(re.search(r"largest corpus .*: ([\d,]+) clips", capsys.readouterr().out)[1].replace(",", ""))
    per_rank = math.ceil((2000 + 0.01 * corpus) / 64)
    assert validation_flops(cfg.model, 64, per_rank / 2, per_rank / 2) / fewest == pytest.approx(0.05, rel=0.01)
