"""Shared helpers: toy configs with overrides and models with fully random weights."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest
import torch

from awam_dist.config import load_config
from awam_dist.model import AffordanceWAM

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
TOY = CONFIGS / "model" / "toy.yaml"


def toy_config(*overrides: str):
    return load_config(TOY, list(overrides))


def random_model(*overrides: str, seed: int = 0) -> AffordanceWAM:
    """A toy model whose every parameter is random (Wan's init zeroes the heads, which would hide bugs)."""
    torch.manual_seed(seed)
    model = AffordanceWAM(toy_config(*overrides).model)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return model


# The files that take longest on the 2-core machine (fresh-clone CI, seconds of one worker each: 330, 250, 180, 150,
# 130, 130, 120, 100, 70, 60, 60), heaviest first. `make test` passes --no-loadscope-reorder, so pytest-xdist hands
# the files out in this order (its default, most tests first, left test_resume.py to start last, and one worker idle
# for its last minutes); the other files follow in collection order.
HEAVY_FIRST = ("test_resume.py", "test_engine.py", "test_training.py", "test_deepspeed.py", "test_compile.py",
               "test_bench_policy.py", "test_checkpoint_damage.py", "test_bundle.py", "test_shards.py",
               "test_host_syncs.py", "test_human_sources.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(Path(str(item.fspath)).name, len(rank)))  # stable for the others


@pytest.fixture(scope="session")
def toy_data() -> Path:
    """The embedded MetaWorld toy data set at data/toy (what configs/stage1_toy.yaml reads), built if missing (by one
    pytest-xdist worker while the others wait on the lock)."""
    import fcntl

    from tools.build_metaworld import PLACEMENT_SCHEME, TOY_DATA, main

    TOY_DATA.parent.mkdir(parents=True, exist_ok=True)
    with open(TOY_DATA.parent / ".toy.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        build = TOY_DATA / "build.json"
        if build.exists() and json.loads(build.read_text()).get("placements") != PLACEMENT_SCHEME:
            shutil.rmtree(TOY_DATA)  # built by an older builder: its episodes are other ones
        if not (TOY_DATA / "report.json").exists():
            main(["--toy"])
    return TOY_DATA


@pytest.fixture(scope="session")
def toy_run(toy_data, tmp_path_factory) -> Path:
    """A 2-step Stage I run of configs/stage1_toy.yaml on the toy shards (2 gloo ranks): a checkpoint to infer with,
    read only. Made once per session: under pytest-xdist by the first worker that needs it, in the directory the
    workers share (their base temporary directory's parent), while the others wait on a lock."""
    import fcntl

    from tests.launch import STAGE1_TOY, launch

    shared = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        shared = shared.parent
    run, done = shared / "toy_run", shared / "toy_run.done"
    with open(shared / "toy_run.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not done.exists():
            shutil.rmtree(run, ignore_errors=True)  # a worker that died while making it
            # validated at its checkpoint (and at step 1): checkpoints/best names it
            launch(2, run, "data.source=shards", "train.steps=2", "checkpoint.every=2", "log.val_every=100",
                   "log.preview_every=0", config=STAGE1_TOY)
            done.touch()
    return run


@pytest.fixture
def generator():
    return torch.Generator().manual_seed(1234)


@pytest.fixture(scope="session")
def deepspeed(tmp_path_factory) -> tuple[str, ...]:
    """Overrides for the DeepSpeed backend, with every parameter partitioned (the toy model's tensors are all
    below zero3.json's persistence threshold, which would keep them gathered) and small buckets."""
    pytest.importorskip("deepspeed")  # an optional dependency of the package
    ds = json.loads((CONFIGS / "deepspeed" / "zero3.json").read_text())
    ds["zero_optimization"].update(stage3_param_persistence_threshold=0, reduce_bucket_size=10000,
                                   stage3_prefetch_bucket_size=10000)
    path = tmp_path_factory.mktemp("deepspeed") / "zero3_toy.json"
    path.write_text(json.dumps(ds))
    return "dist.backend=deepspeed", f"dist.deepspeed_config={path}"
