"""The two training stages on real gloo ranks: the Stage I curriculum in metrics.jsonl, its exact resume,
and Stage II from a Stage I checkpoint (World untouched, Action trained, the 75/25 split)."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch
from safetensors.torch import load_file

from tests.launch import REPO, final_params, launch, max_difference, metrics

STAGE2 = REPO / "launch" / "stage2.py"
STAGE2_TOY = REPO / "configs" / "stage2_toy.yaml"
CURRICULUM = ("train.steps=9", "checkpoint.every=3", "train.micro_batch_size=1", "optim.warmup_steps=0",
              "dist.param_dtype=fp32", "schedule.calibration_steps=2", "schedule.world_warmup_steps=2",
              "schedule.lambda_action.steps=4", "schedule.p_joint.start=0.0", "schedule.p_joint.steps=4",
              "schedule.p_sync.end=1.0", "schedule.p_sync.steps=4", "schedule.p_predicted_world.start=1.0",
              "schedule.p_predicted_world.end=1.0", "schedule.predicted_world_steps=2")


@pytest.fixture(scope="module")
def stage1(tmp_path_factory):
    run = tmp_path_factory.mktemp("stage1")
    proc = launch(2, run, *CURRICULUM)
    (run / "launch.stderr").write_text(proc.stderr)
    return run


@pytest.mark.slow
def test_stage1_metrics_show_the_curriculum(stage1):
    rows = metrics(stage1)
    assert [r["step"] for r in rows] == list(range(1, 10))
    assert [r["phase"] for r in rows] == ["calibration"] * 2 + ["world_warmup"] * 2 + ["action"] * 5
    assert all(r["stage"] == "stage1" and sorted(r["kind"]) == ["human", "robot"] for r in rows)
    for r in rows:
        robot_paths = [p for k, p in zip(r["kind"], r["path"]) if k == "robot"]
        if r["phase"] == "calibration":
            assert set(r["path"]) == {"codec"} and set(r) >= {"loss_rec"} and "loss_rgb" not in r
            assert r["rec_zero"] > 0
        elif r["phase"] == "world_warmup":
            assert set(r["path"]) == {"world"} and "loss_action" not in r and "loss_rgb" in r
        else:
            assert robot_paths[0] in ("joint", "fixed-predicted") and "loss_action" in r
    # 2 calibration updates teach the codec nothing: the check at their end says so, once
    stderr = (stage1 / "launch.stderr").read_text()
    assert stderr.count("codec calibration ended at step 2") == 1
    # and it logs the afd latent's structure once (two unit-RMS codes differ by RMS 2 at most)
    assert stderr.count("afd latent after codec calibration (step 2)") == 1
    assert 0 < rows[1]["afd_latent_rms"] < 2 and "afd_latent_rms" not in rows[2]
    # and stores it as the afd latent scale, in the weights the checkpoints hold (measured, never typed)
    assert float(final_params(stage1)["codec.measured_scale"]) == pytest.approx(rows[1]["afd_latent_rms"], rel=1e-6)
    assert rows[1]["loss_rec"] > 0.5 * rows[1]["rec_zero"]
    lambdas = [r["lambda_action"] for r in rows]
    assert lambdas[:5] == [0, 0, 0, 0, 0] and lambdas[5:] == [0.25, 0.5, 0.75, 1.0]
    assert any(p == "fixed-predicted" for r in rows for p in r["path"])  # p_joint starts at 0
    assert any(p == "joint" for r in rows for p in r["path"])
    predicted = [r for r in rows if "fixed-predicted" in r["path"]]
    assert all(r["predicted_world_s"] > 0 for r in predicted)
    assert all(r["mfu"] is None and r["mem_peak_bytes"] > 0 and 0 <= r["data_wait_frac"] < 1 for r in rows)
    assert all(r["tokens_per_s"] > 0 for r in rows[2:]) and rows[0]["tokens_per_s"] == 0  # codec-only steps


def _stage2(run, *overrides, check=True):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", str(STAGE2),
           "--config", str(STAGE2_TOY), f"run.dir={run}", "dist.device=cpu", "data.source=synthetic",
           "train.micro_batch_size=2", "dist.param_dtype=fp32", "schedule.predicted_world_steps=2",
           "log.wandb=disabled", "log.val_every=0", "log.preview_every=0", *overrides]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=400,
                          env={**__import__("os").environ, "OMP_NUM_THREADS": "1"})
    if check:
        assert proc.returncode == 0, proc.stderr[-6000:]
    return proc


@pytest.mark.slow
def test_stage2_freezes_the_world_trains_the_action_and_splits_75_25(stage1, tmp_path):
    proc = _stage2(tmp_path, f"run.init_from={stage1}", "train.steps=4", "checkpoint.every=4")
    # the Stage I run validated nothing (synthetic data): no checkpoints/best, so its newest checkpoint, said aloud
    assert "has no checkpoints/best" in proc.stderr and metrics(tmp_path)[0]["init_step"] == 9
    before, after = final_params(stage1), final_params(tmp_path)
    assert before.keys() == after.keys()
    for name in before:
        if name.startswith(("world.", "codec.")):
            assert torch.equal(before[name], after[name]), name
    assert max(float((after[n] - before[n]).abs().max()) for n in before if n.startswith("action.")) > 0
    rows = metrics(tmp_path)
    assert all(r["stage"] == "stage2" and r["phase"] == "adaptation" and set(r["kind"]) == {"robot"} for r in rows)
    assert all("loss_action" in r and "loss_rgb" not in r for r in rows)
    predicted, total = sum(r["predicted_samples"] for r in rows), sum(r["adaptation_samples"] for r in rows)
    assert total == 4 * 2 * 2 * 2 and predicted * 4 == total  # 4 steps x 2 micro-batches x 2 samples x 2 ranks


@pytest.mark.slow
def test_stage2_starts_from_an_export_and_refuses_a_stage1_config(stage1, tmp_path):
    from tools.export import export

    latest = stage1 / "checkpoints" / (stage1 / "checkpoints" / "latest").read_text().strip()
    exported = export(latest, tmp_path / "stage1.safetensors", "fp32")
    assert float(load_file(exported)["codec.measured_scale"]) > 0  # the measured afd latent scale travels
    _stage2(tmp_path / "run", f"run.init_from={exported}", "train.steps=1", "optim.lr=0")
    assert max_difference(final_params(tmp_path / "run"), final_params(stage1)) == 0.0  # the scale included
    proc = subprocess.run([sys.executable, str(STAGE2), "--config", str(REPO / "configs" / "stage1_toy.yaml")],
                          cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "use launch/stage1.py" in proc.stderr


ABLATIONS = REPO / "configs" / "ablations"
# Trained here: every layer that changes the model or the curriculum. The human-data scaling layers set one data
# key (tests/test_subset.py), and no_human_no_affordance is two of the layers below (tests/test_config.py).
STAGE1_ABLATIONS = sorted(p.name for p in ABLATIONS.glob("*.yaml") if "stage2" not in p.name
                          and not p.name.startswith("human_data_") and p.name != "no_human_no_affordance.yaml")


def test_every_ablation_has_a_config():
    assert {p.stem for p in ABLATIONS.glob("*.yaml")} == {
        "no_human_data", "no_human_no_affordance", "human_data_20", "human_data_40", "human_data_60",
        "human_data_80", "no_affordance", "no_heat", "no_scalar_affordance", "heat_to_action", "late_fusion",
        "independent_pipeline", "no_predicted_world_stage2"}


@pytest.mark.slow
@pytest.mark.parametrize("name", STAGE1_ABLATIONS)
def test_each_stage1_ablation_trains(name, tmp_path):
    from tests.launch import TOY

    # the 8-slot layers set the paper's 5,000 warmup updates; here the Action phase starts at once
    launch(2, tmp_path, "train.steps=2", "checkpoint.every=2", "train.micro_batch_size=1",
           "schedule.world_warmup_steps=0", config=(TOY, ABLATIONS / name))
    rows = metrics(tmp_path)
    assert len(rows) == 2 and all(r["loss"] is not None and r["loss"] == r["loss"] for r in rows)
    params = final_params(tmp_path)
    if name == "no_affordance.yaml":
        assert not any(n.startswith("codec.") or "afd" in n or "heat" in n for n in params), sorted(params)[:10]
        assert not any(k in r for r in rows for k in ("loss_afd", "loss_heat", "loss_rec"))
    if name == "no_heat.yaml":
        assert not any("heat" in n for n in params) and "loss_afd" in rows[0] and "loss_heat" not in rows[0]
    if name == "no_scalar_affordance.yaml":
        assert not any(n.startswith("codec.") or "afd" in n for n in params) and any("heat" in n for n in params)
        assert "loss_heat" in rows[0] and "loss_afd" not in rows[0] and "loss_action" in rows[0]
    if name == "no_human_data.yaml":  # one robot micro-batch per update, as many robot clips as the 1:1 run
        assert all(r["kind"] == ["robot"] for r in rows)
    if name == "independent_pipeline.yaml":  # no joint path, even where p_joint is 1
        assert all(p.startswith("fixed-") for r in rows for k, p in zip(r["kind"], r["path"]) if k == "robot")


@pytest.mark.slow
def test_stage2_ablation_without_predicted_worlds_trains(stage1, tmp_path):
    _stage2(tmp_path, f"run.init_from={stage1}", "train.steps=2", "checkpoint.every=2", "--config",
            str(ABLATIONS / "no_predicted_world_stage2.yaml"))
    rows = metrics(tmp_path)
    assert sum(r["predicted_samples"] for r in rows) == 0 and all("loss_action" in r for r in rows)
    assert not any("predicted_world_s" in r for r in rows)  # labelled data: no World prediction at all
