"""A fresh run's start-up from Wan2.2 weights on real gloo ranks: the World's shards are filled from the files, each
rank reading only its own rows (no full copy of any tensor, no initialisation of what the weights replace), and
the result equals a single-process load."""

from __future__ import annotations

import json

import pytest
from safetensors.torch import save_file

from awam_dist.model import AffordanceWAM
from awam_dist.model.weights import load_wan_weights
from tests.conftest import random_model, toy_config
from tests.launch import FAST, final_params, launch

pytestmark = pytest.mark.slow


def write_official_shards(directory, state: dict, files: int = 2) -> int:
    """``state`` in the official Wan2.2 layout as ``files`` safetensors shards with an index; its tensor bytes."""
    directory.mkdir(parents=True)
    keys = sorted(state)
    weight_map = {}
    for i in range(files):
        name = f"diffusion_pytorch_model-{i + 1:05d}-of-{files:05d}.safetensors"
        part = {k: state[k].contiguous() for k in keys[i::files]}
        save_file(part, directory / name)
        weight_map.update(dict.fromkeys(part, name))
    (directory / "diffusion_pytorch_model.safetensors.index.json").write_text(json.dumps({"weight_map": weight_map}))
    return sum(v.numel() * v.element_size() for v in state.values())


def test_each_rank_reads_its_own_rows_and_the_load_equals_one_process(tmp_path):
    world = {k.removeprefix("world."): v.clone() for k, v in random_model(seed=3).state_dict().items()
             if k.startswith("world.") and not k.startswith(("world.afd_", "world.heat_"))}
    total = write_official_shards(tmp_path / "wan", world)
    common = (*FAST, "train.steps=1", "checkpoint.every=1", "optim.lr=0", "train.micro_batch_size=2")
    proc = launch(2, tmp_path / "run", *common, f"run.wan_weights={tmp_path / 'wan'}")
    read = float(proc.stderr.split("MiB read by this rank")[0].rsplit(",", 1)[1])
    assert read * 2**20 < 0.6 * total  # half of the rows, plus rounding of uneven shards

    # Today's load, in one process: the run's seeded initialisation of every parameter, then the Wan weights on top.
    fresh = tmp_path / "fresh"
    launch(2, fresh, *common)
    reference = AffordanceWAM(toy_config().model)
    reference.load_state_dict(final_params(fresh))
    load_wan_weights(reference, tmp_path / "wan")
    expected, loaded = reference.state_dict(), final_params(tmp_path / "run")
    assert loaded.keys() == expected.keys()
    for name in loaded:
        assert (loaded[name] == expected[name]).all(), name
