"""dist.backend=deepspeed (ZeRO-3) on 2 gloo ranks through the real entry point.

Training with the 1:1 human/robot mix, checkpoints, parity with FSDP2 (which also checks Wan
weight loading, clipping and the gradient accumulation of the Action Expert after a human
micro-batch), and the skipping of non-finite steps. Exact resume, from every phase of the
curriculum and after a killed rank, is in test_resume.py.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import pytest
from safetensors.torch import save_file

pytest.importorskip("deepspeed")  # an optional dependency of the package

from awam_dist.distributed.verify import completeness_problem, read_meta  # noqa: E402
from awam_dist.distributed.deepspeed import consolidated_model_state_deepspeed  # noqa: E402
from awam_dist.model import AffordanceWAM  # noqa: E402
from tests.conftest import random_model, toy_config  # noqa: E402
from tests.launch import FAST, final_params, launch, max_difference, metrics  # noqa: E402

pytestmark = pytest.mark.slow

# Step 4 (index 3) starts with a human micro-batch: the resumed run's first backward skips the Action Expert.
SHORT = ("train.micro_batch_size=1", "train.steps=6", "checkpoint.every=3", "optim.schedule=cosine",
         "optim.warmup_steps=1")


def checkpoint(run_dir: Path, step: int | None = None) -> Path:
    root = run_dir / "checkpoints"
    return root / (f"step_{step:08d}" if step else (root / "latest").read_text().strip())


def params(run_dir: Path, step: int | None = None) -> dict:
    return consolidated_model_state_deepspeed(checkpoint(run_dir, step))


@pytest.fixture(scope="module")
def straight(tmp_path_factory, deepspeed) -> Path:
    """6 steps in bf16 (the backend's default), checkpoints at steps 3 and 6.

    Beside a torch extension lock that a run killed while DeepSpeed compiled its shared-memory op left behind:
    the engine must not build that op (it would wait on the lock until the launch times out)."""
    run_dir = tmp_path_factory.mktemp("straight")
    extensions = tmp_path_factory.mktemp("torch_extensions")
    (extensions / "deepspeed_shm_comm").mkdir()
    (extensions / "deepspeed_shm_comm" / "lock").touch()
    launch(2, run_dir, *SHORT, *deepspeed, env={"TORCH_EXTENSIONS_DIR": str(extensions)})
    return run_dir


def test_trains_human_and_robot_micro_batches(straight):
    rows = metrics(straight)
    assert [r["step"] for r in rows] == [1, 2, 3, 4, 5, 6]
    assert all(sorted(r["kind"]) == ["human", "robot"] for r in rows)
    assert {tuple(r["kind"]) for r in rows} == {("human", "robot"), ("robot", "human")}  # both orders ran
    for r in rows:
        assert not r["skipped"]
        assert all(math.isfinite(r[k]) for k in ("loss", "loss_rgb", "loss_afd", "loss_heat", "loss_action", "lr"))
        assert 0 < r["grad_norm"] < math.inf
    assert rows[-1]["loss"] < rows[0]["loss"]

    for step in (3, 6):
        path = checkpoint(straight, step)
        assert completeness_problem(path) is None
        assert read_meta(path)["world_size"] == 2
        ds_files = set(read_meta(path)["files"])
        assert {f"deepspeed/zero3/{kind}" for kind in ("zero_pp_rank_0_mp_rank_00_model_states.pt",
                                                       "zero_pp_rank_1_mp_rank_00_model_states.pt",
                                                       "bf16_zero_pp_rank_0_mp_rank_00_optim_states.pt",
                                                       "bf16_zero_pp_rank_1_mp_rank_00_optim_states.pt")} <= ds_files
    assert checkpoint(straight) == checkpoint(straight, 6)

    final, earlier = params(straight), params(straight, 3)
    shapes = {name: p.shape for name, p in AffordanceWAM(toy_config().model).state_dict().items()}  # buffers too
    assert {name: t.shape for name, t in final.items()} == shapes
    assert all(t.isfinite().all() for t in final.values())
    assert max_difference(final, earlier) > 0


def test_resume_on_another_world_size_is_a_clear_error(straight, tmp_path, deepspeed):
    run_dir = tmp_path / "one_rank"
    shutil.copytree(straight, run_dir)
    proc = launch(1, run_dir, *SHORT, *deepspeed, check=False)
    assert proc.returncode != 0
    assert "written by 2 ranks and this run has 1" in proc.stdout + proc.stderr
    assert "do not reshard" in proc.stdout + proc.stderr


def test_matches_fsdp2_and_loads_wan_weights(tmp_path, deepspeed):
    """fp32 ZeRO-3 and fp32 FSDP2 from the same Wan weights reach the same parameters (to 1e-6) with clipping on
    and the afd target scaled by an override (model.codec.latent_scale) rather than the measured scale."""
    world = {k.removeprefix("world."): v.clone() for k, v in random_model().state_dict().items()
             if k.startswith("world.") and not k.startswith(("world.afd_", "world.heat_"))}
    weights = tmp_path / "wan" / "diffusion_pytorch_model.safetensors"
    weights.parent.mkdir()
    save_file(world, weights)
    common = (*FAST, "train.steps=3", "checkpoint.every=3", f"run.wan_weights={weights.parent}",
              "optim.warmup_steps=2", "train.grad_clip=0.05", "model.codec.latent_scale=0.4")
    launch(2, tmp_path / "fsdp2", *common)
    launch(2, tmp_path / "deepspeed", *common, *deepspeed)

    ours, reference = params(tmp_path / "deepspeed"), final_params(tmp_path / "fsdp2")
    assert max_difference(ours, reference) < 1e-6
    for row, ref in zip(metrics(tmp_path / "deepspeed"), metrics(tmp_path / "fsdp2"), strict=True):
        assert row["kind"] == ref["kind"] and row["lr"] == ref["lr"]
        assert row["loss"] == pytest.approx(ref["loss"], rel=1e-6)
        assert row["grad_norm"] == pytest.approx(ref["grad_norm"], rel=1e-5)
    # Three steps of lr <= 1e-3 move a weight by a few 1e-3; the file differs from a fresh init by ~0.1.
    assert max(float((ours[f"world.{k}"] - v).abs().max()) for k, v in world.items()) < 1e-2
    assert float((ours["world.heat_patch_embedding.weight"] - world["patch_embedding.weight"]).abs().max()) < 1e-2


def test_non_finite_steps_are_skipped(tmp_path, deepspeed):
    """lr = 1e30 blows the weights up after step 1; steps 2 and 3 are then skipped without touching them."""
    run_dir = tmp_path / "blowup"
    launch(2, run_dir, "train.micro_batch_size=1", "train.steps=3", "checkpoint.every=1", "checkpoint.keep=3",
           "optim.lr=1e30", "optim.warmup_steps=4", *deepspeed)
    rows = metrics(run_dir)
    assert [r["skipped"] for r in rows] == [False, True, True]
    assert rows[-1]["skipped_steps"] == 2
    assert rows[1]["loss"] is None  # non-finite values are logged as null
    assert rows[2]["lr"] > rows[1]["lr"]  # the schedule is a function of the step: it advances on skipped steps
    assert max_difference(params(run_dir, 1), params(run_dir, 3)) == 0.0
