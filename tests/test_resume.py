"""Resume from any moment of a run, on real gloo ranks: a checkpoint from every phase of the Stage I curriculum
(codec calibration, World-only warmup, the Action ramps, a step whose last micro-batch was human) and from Stage
II continues exactly as the run that never stopped, for FSDP2 (async saves, and sync ones in the other chains), for
DeepSpeed ZeRO-3 (one of its stops a killed rank), and, resharded, on 1 and 4 ranks (the log says so).

Every chain is compared with one straight run on every metrics row (losses, grad norm, curriculum) and on the
final parameters: exactly where the batch split is the same, within fp32 rounding where the world size changes.
Stage II checkpoints hold the Action Expert only and refer to their init, which must not move or change.
"""

from __future__ import annotations

import json
import shutil

import pytest
import torch.distributed.checkpoint as dcp

from awam_dist.config import load_config
from awam_dist.data.sampler import batch_kinds
from awam_dist.distributed.checkpoint import INIT, consolidated_model_state
from awam_dist.train.schedule import step_plan
from tests.launch import REPO, STAGE2, TOY, assert_same_run, final_params, launch, max_difference, metrics

pytestmark = pytest.mark.slow

# 9 updates: codec calibration (steps 1-2), World-only warmup (3-4), Action pre-training with ramps (5-9).
# 2 ranks x 2 samples per micro-batch, so that 1 rank x 4 and 4 ranks x 1 see the same global batches.
CURRICULUM = ("train.steps=9", "checkpoint.every=3", "train.micro_batch_size=2", "optim.warmup_steps=1",
              "optim.schedule=cosine", "dist.param_dtype=fp32", "schedule.calibration_steps=2",
              "schedule.world_warmup_steps=2", "schedule.lambda_action.steps=4", "schedule.p_joint.start=0.25",
              "schedule.p_joint.steps=4", "schedule.p_sync.end=1.0", "schedule.p_sync.steps=4",
              "schedule.p_predicted_world.end=1.0", "schedule.p_predicted_world.steps=4",
              "schedule.predicted_world_steps=2")
# Where the chains stop and resume: in calibration (the World and the Action Expert have never had a gradient),
# in World-only warmup (the Action Expert has none), at the first Action step; each of these steps ends with a
# human micro-batch, so the Action Expert's last gradient came from the step's first micro-batch.
STOPS = (1, 3, 5)
PARITY = 1e-5  # fp32, another world size: the same sums in another order


def test_the_stops_cover_every_phase_after_human_last_micro_batches():
    cfg = load_config(TOY, list(CURRICULUM)).schedule
    assert [step_plan(cfg, stop - 1).phase for stop in STOPS] == ["calibration", "world_warmup", "action"]
    assert all(batch_kinds(0, stop - 1, 2, 0.5)[-1] == "human" for stop in STOPS)


def chain(run_dir, stops, *overrides, ranks=None, micro_batches=None, crash_at=None):
    """Run to each stop in turn (a checkpoint, then a new launch that resumes from it), then to the end; the stop
    ``crash_at`` is a rank killing itself after that step's checkpoint (AWAM_FAULT_AT_STEP). The launches' results."""
    procs = []
    for i, stop in enumerate([*stops, None]):
        nproc = 2 if ranks is None else ranks[i]
        batch = () if micro_batches is None else (f"train.micro_batch_size={micro_batches[i]}",)
        if stop is not None and stop == crash_at:
            procs.append(launch(nproc, run_dir, *overrides, *batch, env={"AWAM_FAULT_AT_STEP": str(stop)},
                                check=False))
            assert procs[-1].returncode != 0 and "kills itself" in procs[-1].stderr
            assert metrics(run_dir)[-1]["step"] == stop
            continue
        until = () if stop is None else (f"train.stop_at={stop}",)
        procs.append(launch(nproc, run_dir, *overrides, *batch, *until))
    return procs


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    run = tmp_path_factory.mktemp("straight")
    launch(2, run, *CURRICULUM)
    return run


def test_resume_from_every_phase_is_exact_with_async_saves(straight, tmp_path):
    # the straight run saved synchronously: async checkpoints hold the same state (the other chains save in sync)
    procs = chain(tmp_path, STOPS, *CURRICULUM, "checkpoint.async_save=true")
    assert all("async save of step" in p.stderr for p in procs)
    assert_same_run(tmp_path, straight)


def test_resume_from_every_phase_on_other_world_sizes(straight, tmp_path):
    procs = chain(tmp_path, STOPS, *CURRICULUM, ranks=(2, 1, 4, 2), micro_batches=(2, 4, 1, 2))
    for proc, (written, now) in zip(procs[1:], ((2, 1), (1, 4), (4, 2))):
        assert f"was written by {written} ranks, this run has {now}" in proc.stderr
        assert "data positions restart deterministically" in proc.stderr
    a, b = metrics(tmp_path), metrics(straight)
    assert [r["step"] for r in a] == [r["step"] for r in b] and [r["path"] for r in a] == [r["path"] for r in b]
    for x, y in zip(a, b):
        for key in ("loss", "loss_rgb", "loss_afd", "loss_heat", "loss_rec", "loss_action", "grad_norm"):
            assert (x.get(key) is None) == (y.get(key) is None), (x["step"], key)
            if x.get(key) is not None:
                assert x[key] == pytest.approx(y[key], rel=1e-5), (x["step"], key)
    assert max_difference(final_params(tmp_path), final_params(straight)) < PARITY


def test_deepspeed_resume_from_every_phase_is_exact_and_idle_parts_match_fsdp2(straight, tmp_path, deepspeed):
    ds_straight, ds_chain = tmp_path / "straight", tmp_path / "chain"
    launch(2, ds_straight, *CURRICULUM, *deepspeed)
    chain(ds_chain, STOPS, *CURRICULUM, *deepspeed, crash_at=3)  # the stop in warmup: a rank killed, not a stop_at
    assert_same_run(ds_chain, ds_straight)
    # The Action Expert first trains at step 5: the step count and bias correction of its first update, and no
    # weight decay before it, as FSDP2's lazily created AdamW state has them.
    assert max_difference(final_params(ds_straight), final_params(straight)) < PARITY


STAGE2_TOY = REPO / "configs" / "stage2_toy.yaml"
STAGE2_RUN = ("train.steps=4", "checkpoint.every=2", "train.micro_batch_size=2", "dist.param_dtype=fp32",
              "schedule.predicted_world_steps=2", "log.val_every=0", "log.preview_every=0")


def stage2(run_dir, init, *overrides, check=True):
    return launch(2, run_dir, *STAGE2_RUN, f"run.init_from={init}", *overrides, script=STAGE2, config=STAGE2_TOY,
                  check=check)


def test_stage2_checkpoints_hold_the_action_expert_and_resume_exactly(straight, tmp_path):
    one, two = tmp_path / "straight", tmp_path / "chain"
    stage2(one, straight)
    stage2(two, straight, "train.stop_at=2", "checkpoint.async_save=true")
    stage2(two, straight)
    assert_same_run(two, one)

    checkpoint = two / "checkpoints" / "step_00000004"
    stored = dcp.FileSystemReader(str(checkpoint)).read_metadata().state_dict_metadata
    parts = {key.removeprefix("model.").removeprefix("optim.state.").split(".")[0] for key in stored
             if key.startswith(("model.", "optim.state."))}
    assert parts == {"action"}
    init = json.loads((checkpoint / INIT).read_text())
    assert init["path"] == str((straight / "checkpoints" / "step_00000009").resolve())
    whole, stage1 = consolidated_model_state(checkpoint), final_params(straight)
    assert whole.keys() == stage1.keys()
    assert all((whole[k] == stage1[k]).all() for k in whole if not k.startswith("action."))
    assert any((whole[k] != stage1[k]).any() for k in whole if k.startswith("action."))
    size = sum(f.stat().st_size for f in checkpoint.rglob("*"))
    assert size < 0.6 * sum(f.stat().st_size for f in (straight / "checkpoints" / "step_00000009").rglob("*"))


def test_stage2_resume_refuses_an_init_that_moved_or_changed(straight, tmp_path):
    init = tmp_path / "stage1"
    shutil.copytree(straight / "checkpoints" / "step_00000009", init)
    run = tmp_path / "run"
    stage2(run, init, "train.stop_at=2")
    shard = next(init.glob("*.distcp"))
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF  # the same size, other weights
    shard.write_bytes(bytes(data))
    proc = stage2(run, init, check=False)
    assert proc.returncode != 0 and "which has changed since" in proc.stderr
    shutil.move(init, tmp_path / "elsewhere")
    proc = stage2(run, init, check=False)
    assert proc.returncode != 0 and "which no longer exists" in proc.stderr
    assert [r["step"] for r in metrics(run)] == [1, 2]  # nothing was trained on the wrong World
