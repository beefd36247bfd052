"""Damaged checkpoints on 2 gloo ranks, through the real entry point: the toy Stage I run on its shards
(configs/stage1_toy.yaml on data/toy), trained to step 8 with checkpoints at 4 and 8, has bytes of its step-8
checkpoint overwritten (the same size, as bit rot or a bad copy leaves it) and is relaunched with run.resume=auto.
It sets step 8 aside, resumes from step 4 and continues exactly as the run that was never damaged. The ``data``
case is issue 34's repro as written (4,096 bytes in the middle of the newest checkpoint's largest .distcp). An
explicit run.resume or run.init_from of a damaged checkpoint is refused, naming the file."""

from __future__ import annotations

import json
import shutil

import pytest

from awam_dist.distributed.checkpoint import BAD
from awam_dist.distributed.verify import COMPLETE
from tests.launch import STAGE1_TOY, assert_same_run, launch, metrics
from tests.test_digests import damage

pytestmark = pytest.mark.slow

# the user's toy run (its first 8 updates: codec calibration), without validation
RUN = ("data.source=shards", "train.steps=8", "checkpoint.every=4", "log.val_every=0", "log.preview_every=0")


def largest_distcp(checkpoint):
    return max(checkpoint.glob("*.distcp"), key=lambda f: f.stat().st_size)


@pytest.fixture(scope="module")
def straight(toy_data, tmp_path_factory):
    run = tmp_path_factory.mktemp("straight")
    launch(2, run, *RUN, config=STAGE1_TOY)
    return run


def damaged_copy(straight, tmp_path, what):
    run = tmp_path / "run"
    shutil.copytree(straight, run)
    newest = run / "checkpoints" / "step_00000008"
    if what == "data":  # tensor bytes: DCP would load them without a word
        target = largest_distcp(newest)
        damage(target)
    elif what == "data-header":  # the first item's zip header: DCP fails on it (the crash of issue 34)
        target = largest_distcp(newest)
        damage(target, at=0, size=64)
    elif what == "metadata":
        target = newest / ".metadata"
        damage(target)
    else:  # complete.json, still valid JSON: a digest it records changed by one character
        target = newest / COMPLETE
        meta = json.loads(target.read_text())
        name = sorted(meta["digests"]["files"])[-1]
        value = meta["digests"]["files"][name]
        meta["digests"]["files"][name] = ("1" if value[0] == "0" else "0") + value[1:]
        target.write_text(json.dumps(meta, indent=1))
    return run, target.name


@pytest.mark.parametrize("what", ["data", "data-header", "metadata", "complete"])
def test_resume_falls_back_past_a_damaged_checkpoint_and_continues_exactly(straight, tmp_path, what):
    run, damaged = damaged_copy(straight, tmp_path, what)
    proc = launch(2, run, *RUN, "run.resume=auto", config=STAGE1_TOY)
    assert f"checkpoint step_00000008 failed verification: {run}/checkpoints/step_00000008/{damaged}" in proc.stderr
    assert "resumed from" in proc.stderr and "step_00000004 at step 4" in proc.stderr
    aside = run / "checkpoints" / BAD / "step_00000008"
    assert damaged in json.loads((aside / "bad.json").read_text())["problems"][0]
    assert [r["step"] for r in metrics(run)] == list(range(1, 9))
    assert_same_run(run, straight)  # the redone steps 5-8: the same metrics rows and final parameters


def test_explicit_paths_to_a_damaged_checkpoint_are_refused(straight, tmp_path):
    run, damaged = damaged_copy(straight, tmp_path, "data")
    checkpoint = run / "checkpoints" / "step_00000008"
    proc = launch(2, run, *RUN, f"run.resume={checkpoint}", config=STAGE1_TOY, check=False)
    assert proc.returncode != 0 and f"is damaged: {checkpoint}/{damaged}: its content differs" in proc.stderr
    proc = launch(2, tmp_path / "other", *RUN, f"run.init_from={checkpoint}", config=STAGE1_TOY, check=False)
    assert proc.returncode != 0 and f"run.init_from: checkpoint {checkpoint.resolve()} is damaged" in proc.stderr
    assert damaged in proc.stderr
    assert checkpoint.is_dir() and not (run / "checkpoints" / BAD).exists()  # refused, nothing moved

