"""The FLOPs model (awam_dist/train/flops.py) against PyTorch's FlopCounterMode on the meta device, at full width."""

from __future__ import annotations

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from awam_dist.config import load_config
from awam_dist.train.flops import (action_block_flops, action_forward_flops, micro_batch_flops, world_block_flops,
                                   world_forward_flops)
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
