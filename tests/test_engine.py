"""The distributed engine on real gloo ranks (torchrun / accelerate launch of launch/stage1.py).

Every run uses the toy model with fp32 compute (``dist.param_dtype=fp32``) unless it says
otherwise, so runs that differ only in how the global batch is split agree to fp32 rounding
(reduction order): parameters within PARITY after 8 AdamW steps. Runs that repeat the same
split (resume, fault restart, async save) must agree exactly. A run's randomness is a
function of the global sample index (data/synthetic.py), not of the world size.
"""

import shutil
import sys

import pytest

from awam_dist.distributed.checkpoint import Checkpointer, consolidated_model_state
from awam_dist.config import CheckpointConfig
from tests.launch import REPO, computed, final_params, launch, max_difference, metrics

pytestmark = pytest.mark.slow

PARITY = 1e-5  # max abs parameter difference, fp32 compute, different batch splits
BF16_PARITY = 2e-3  # the same with bf16 compute (parameters are O(0.1-1); bf16 has 8 mantissa bits)
# 2 ranks x 2 samples = 4 samples per micro-batch, 2 micro-batches (1 human + 1 robot) per step.
BASE = ("train.steps=8", "checkpoint.every=4", "checkpoint.keep=2", "dist.param_dtype=fp32",
        "optim.warmup_steps=2", "optim.schedule=cosine")


def rows(run_dir, steps=None):
    return computed([row for row in metrics(run_dir) if steps is None or row["step"] in steps])


def assert_close_rows(a, b, rel=1e-5):
    assert [r["step"] for r in a] == [r["step"] for r in b]
    for x, y in zip(a, b):
        assert x["kind"] == y["kind"]
        for key in ("loss", "loss_rgb", "loss_afd", "loss_heat", "loss_rec", "loss_action", "grad_norm"):
            assert x[key] == pytest.approx(y[key], rel=rel), (x["step"], key)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """8 steps straight on 2 ranks, checkpoints at 4 and 8."""
    run = tmp_path_factory.mktemp("reference")
    launch(2, run, *BASE, "train.micro_batch_size=2")
    return run


def test_two_ranks_match_one_process(reference, tmp_path):
    launch(1, tmp_path, *BASE, "train.micro_batch_size=4")
    assert_close_rows(rows(tmp_path), rows(reference))
    assert max_difference(final_params(tmp_path), final_params(reference)) < PARITY


def test_two_ranks_match_one_process_in_bf16(tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    bf16 = (*BASE, "train.steps=5", "dist.param_dtype=bf16")
    launch(1, one, *bf16, "train.micro_batch_size=2")
    launch(2, two, *bf16, "train.micro_batch_size=1")
    assert_close_rows(rows(one), rows(two), rel=1e-2)
    assert max_difference(final_params(one), final_params(two)) < BF16_PARITY


def test_hsdp_on_four_ranks_matches_fsdp_on_two(reference, tmp_path):
    # 2 replicas x 2 shards, 1 sample each: the reference's global batches split another way
    proc = launch(4, tmp_path, *BASE, "train.micro_batch_size=1", "dist.mesh=hsdp", "dist.shard_size=2")
    assert "mesh ('replicate', 'shard') (2, 2)" in proc.stderr
    assert_close_rows(rows(tmp_path), rows(reference))
    assert max_difference(final_params(tmp_path), final_params(reference)) < PARITY


def test_killed_rank_restarts_and_finishes_like_a_clean_run(reference, tmp_path):
    accelerate = (sys.executable, "-m", "accelerate.commands.launch", "--config_file",
                  str(REPO / "configs" / "accelerate" / "cpu_gloo.yaml"), "--max_restarts", "1")
    proc = launch(2, tmp_path, *BASE, "train.micro_batch_size=2", launcher=accelerate,
                  env={"AWAM_FAULT_AT_STEP": "6"})
    assert "kills itself" in proc.stderr and "resumed from" in proc.stderr
    assert max_difference(final_params(tmp_path), final_params(reference)) == 0.0
    assert rows(tmp_path) == rows(reference)  # steps 5-6 of the failed attempt were dropped and redone


def test_truncated_or_half_written_checkpoints_are_never_resumed(reference, tmp_path):
    shutil.copytree(reference, tmp_path, dirs_exist_ok=True)
    checkpoints = tmp_path / "checkpoints"
    newest = checkpoints / "step_00000008"
    shard = next(newest.glob("*.distcp"))
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])  # truncated
    shutil.copytree(newest, checkpoints / "step_00000012")
    (checkpoints / "step_00000012" / "complete.json").unlink()  # half-written: never published
    (checkpoints / ".tmp-step_00000016").mkdir()  # interrupted save
    assert Checkpointer(tmp_path, CheckpointConfig(), 0, 1).resolve("auto") == checkpoints / "step_00000004"

    proc = launch(2, tmp_path, *BASE, "train.micro_batch_size=2")
    assert "ignoring incomplete checkpoint" in proc.stderr and "resumed from" in proc.stderr
    assert "step_00000004" in proc.stderr.split("resumed from")[1].splitlines()[0]
    assert max_difference(final_params(tmp_path), final_params(reference)) == 0.0


@pytest.mark.parametrize("mode", ["full", "selective"])
def test_activation_checkpointing_changes_nothing(reference, tmp_path, mode):
    launch(2, tmp_path, *BASE, "train.micro_batch_size=2", "train.stop_at=2",
           f"dist.activation_checkpointing={mode}")
    assert_close_rows(rows(tmp_path), rows(reference, range(1, 3)), rel=1e-6)


def test_async_save_gives_the_same_checkpoints(reference, tmp_path):
    proc = launch(2, tmp_path, *BASE, "train.micro_batch_size=2", "checkpoint.async_save=true")
    assert "async save of step 4 published" in proc.stderr
    steps = sorted(p.name for p in (tmp_path / "checkpoints").glob("step_*"))
    assert steps == ["step_00000004", "step_00000008"]
    for name in steps:
        a = consolidated_model_state(tmp_path / "checkpoints" / name)
        b = consolidated_model_state(reference / "checkpoints" / name)
        assert max_difference(a, b) == 0.0


def test_non_finite_steps_are_skipped_then_the_run_stops(tmp_path):
    proc = launch(1, tmp_path, *BASE, "optim.lr=1e30", "optim.warmup_steps=0", "train.max_skipped_in_row=2",
                  check=False)
    assert proc.returncode != 0
    assert "2 steps in a row had a non-finite loss or gradient" in proc.stderr
    log = metrics(tmp_path)
    assert [r["skipped"] for r in log][-2:] == [True, True] and log[-1]["skipped_steps"] == 2
    assert not (tmp_path / "checkpoints" / "step_00000004").exists()


def test_export_writes_consolidated_safetensors_and_config(reference, tmp_path):
    from safetensors.torch import load_file

    from awam_dist.distributed.verify import export_problems
    from tools.export import export

    checkpoint = reference / "checkpoints" / "step_00000008"
    state = consolidated_model_state(checkpoint)
    for dtype in ("fp32", "bf16"):
        out = export(checkpoint, tmp_path / f"model_{dtype}.safetensors", dtype)
        exported = load_file(str(out))
        assert exported.keys() == state.keys()
        assert {k.split(".")[0] for k in exported} == {"world", "action", "codec"}
        for k, v in exported.items():
            assert str(v.dtype) == ("torch.float32" if dtype == "fp32" else "torch.bfloat16")
            tolerance = 0 if dtype == "fp32" else 1e-2 * float(state[k].abs().max() + 1e-3)
            assert float((v.float() - state[k]).abs().max()) <= tolerance, k
        assert "model:" in out.with_suffix(".yaml").read_text()
        assert export_problems(out) == [] and len(out.with_suffix(".sha256").read_text().splitlines()) == 2


def test_frozen_world_stays_fixed_while_the_action_expert_trains(tmp_path):
    # Stage II's freezing, with human micro-batches too: their loss has no gradient and their backward is skipped.
    launch(2, tmp_path, *BASE, "train.micro_batch_size=1", "train.stop_at=3", "checkpoint.every=1",
           "checkpoint.keep=3", "train.freeze=[world,codec]")
    first, last = (consolidated_model_state(tmp_path / "checkpoints" / f"step_0000000{s}") for s in (1, 3))
    for name in first:
        changed = not (first[name] == last[name]).all()
        assert changed == name.startswith("action."), name
    assert {r["kind"].count("robot") for r in metrics(tmp_path)} == {1}


def test_action_expert_in_one_unit_kept_gathered_changes_nothing(reference, tmp_path):
    """dist.action_unit_blocks=0 (every Action block in one FSDP2 unit) with the unit kept gathered from forward to
    backward computes the reference run's steps."""
    proc = launch(2, tmp_path, *BASE, "train.micro_batch_size=2", "dist.action_unit_blocks=0",
                  "dist.action_reshard_after_forward=false")
    assert "the Action blocks in 1 unit(s), kept gathered from forward to backward" in proc.stderr
    assert_close_rows(rows(tmp_path), rows(reference), rel=1e-6)
    assert max_difference(final_params(tmp_path), final_params(reference)) < 1e-6
