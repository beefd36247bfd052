"""Validation as the paper does it: a stratified holdout of every training source (never trained on) beside the
fixed validation set, validation losses at every checkpoint, and ``checkpoints/best`` chosen by a configured
metric, which ``run.init_from``, export and policies can name."""

from __future__ import annotations

import json

import pytest

from awam_dist.config import ConfigError, load_config
from awam_dist.data.subset import holdout_split
from awam_dist.distributed.checkpoint import BEST, consolidated_model_state, model_checkpoint
from tests.launch import TOY, launch, metrics
from tests.test_shards import write_source


def test_holdout_takes_shards_of_every_source_and_is_disjoint_and_fixed(tmp_path):
    human, _ = write_source(tmp_path, "human", "human", shards=8, per_shard=2)
    robot, _ = write_source(tmp_path, "robot", "robot", shards=3, per_shard=2)
    train, held = holdout_split([human, robot], 0.25)
    assert [s.name for s in held] == ["human/holdout", "robot/holdout"]  # stratified by source
    for t, h, n, k in zip(train, held, (8, 3), (2, 1)):
        assert len(h.expand()) == k and len(t.expand()) == n - k
        assert not set(t.expand()) & set(h.expand()) and t.kind == h.kind
    assert holdout_split([human, robot], 0.25) == (train, held)  # the same on every rank and run
    _, bigger = holdout_split([human, robot], 0.5)
    assert set(held[0].expand()) <= set(bigger[0].expand())
    single, _ = write_source(tmp_path / "one", "solo", "robot", shards=1, per_shard=2)
    with pytest.raises(ValueError, match="at least 2"):
        holdout_split([single], 0.1)


def test_holdout_fraction_is_checked_at_load():
    with pytest.raises(ConfigError, match="data.holdout"):
        load_config(TOY, ["data.holdout=1.0"])


@pytest.mark.slow
def test_checkpoints_best_follows_the_holdout_loss_and_is_a_model_source(tmp_path):
    human, _ = write_source(tmp_path / "data", "people", "human", shards=4, per_shard=4, seed=1)
    robot, _ = write_source(tmp_path / "data", "arms", "robot", shards=4, per_shard=4, seed=2)
    sources = "[" + ", ".join(f"{{name: {s['name']}, kind: {s['kind']}, shards: ['{s['shards']}']}}"
                              for s in (human, robot)) + "]"
    run = tmp_path / "run"
    launch(2, run, "data.source=shards", f"data.sources={sources}", "data.stats=[]", "data.holdout=0.25",
           "train.steps=6", "train.micro_batch_size=1", "checkpoint.every=2", "checkpoint.keep=1",
           "checkpoint.best_metric=val/holdout/arms/loss_action", "log.val_every=3", "optim.lr=3e-3")
    rows = {r["step"]: r for r in metrics(run)}
    metric = "val/holdout/arms/loss_action"
    scores = {step: rows[step][metric] for step in (2, 4, 6)}  # every checkpoint was validated
    assert metric in rows[3] and metric not in rows[5] and rows[2]["val/holdout/arms/clips"] == 4  # 1 of 4 shards
    best_step = min(scores, key=scores.get)
    root = run / "checkpoints"
    best = json.loads((root / BEST).read_text())
    assert best["checkpoint"] == f"step_{best_step:08d}" and best["value"] == pytest.approx(scores[best_step])
    kept = {p.name for p in root.glob("step_*")}
    assert kept == {"step_00000006", best["checkpoint"]}  # keep 1, and the best
    assert model_checkpoint(root / BEST) == root / best["checkpoint"]
    assert consolidated_model_state(model_checkpoint(root / BEST)).keys()


@pytest.mark.slow
def test_stage2_starts_from_the_checkpoint_its_stage1_run_selected(toy_run, tmp_path):
    """configs/stage2_toy.yaml with run.init_from the toy Stage I run directory: it loads the checkpoint that run's
    checkpoints/best names, says so in its log and in its first metrics row."""
    from tests.launch import REPO, STAGE2

    best = json.loads((toy_run / "checkpoints" / BEST).read_text())
    selected = (toy_run / "checkpoints" / best["checkpoint"]).resolve()
    proc = launch(1, tmp_path, "data.source=shards", f"run.init_from={toy_run}", "train.steps=1", "checkpoint.every=1",
                  "log.val_every=100", "log.preview_every=0", script=STAGE2, config=REPO / "configs" / "stage2_toy.yaml")
    first = metrics(tmp_path)[0]
    assert first["init_from"] == str(selected) and first["init_step"] == int(best["checkpoint"].split("_")[1])
    assert f"initialised from {selected} (step {first['init_step']})" in proc.stderr
    assert "has no checkpoints/best" not in proc.stderr and "val/all/robot/loss_action" in first
