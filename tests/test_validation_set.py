"""The validation set as the paper defines it (issue 30 item 1): a fixed, stratified set of clips plus the holdout,
split over ranks, scored per part, source and kind (data/validation_set.py, train/validation.py).

One process here; the multi-rank runs are tests/test_metaworld.py (the toy config, 2 ranks) and
tests/test_holdout_and_best.py. Sharding is checked by summing the per-rank sums of ranks 0 and 1 of 2.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from awam_dist.config import ConfigError, load_config
from awam_dist.data.batches import collate
from awam_dist.data.schema import validate
from awam_dist.data.shard_format import ShardWriter, read_groups
from awam_dist.data.subset import holdout_split
from awam_dist.data.synthetic import sample_noise
from awam_dist.data.validation_set import (FIXED, HOLDOUT, rank_batches, stratified_counts, validation_groups)
from awam_dist.train.validation import VAL_STEP, Validator, metric_rows
from tests.conftest import TOY, random_model
from tests.test_shards import make_sample, write_source


@pytest.fixture(scope="module")
def sources(tmp_path_factory):
    root = tmp_path_factory.mktemp("val")
    val_a, _ = write_source(root, "val_a", "robot", shards=3, per_shard=4, seed=1)  # 12 clips
    val_b, _ = write_source(root, "val_b", "human", shards=1, per_shard=4, seed=2)  # 4 clips
    arms, _ = write_source(root, "arms", "robot", shards=5, per_shard=3, seed=3)
    people, _ = write_source(root, "people", "human", shards=4, per_shard=2, seed=4)
    return root, [val_a, val_b], [arms, people]


def test_stratified_counts_share_the_total_by_source_size():
    assert stratified_counts({"a": 12, "b": 4}, 8) == {"a": 6, "b": 2}
    assert stratified_counts({"a": 12, "b": 4}, 0) == {"a": 12, "b": 4}  # 0: every clip
    assert stratified_counts({"a": 100, "b": 1}, 10) == {"a": 9, "b": 1}  # at least one of each source
    assert sum(stratified_counts({"a": 7, "b": 7, "c": 7}, 10).values()) == 10


def test_the_parts_are_fixed_stratified_and_exactly_the_holdout(sources, tmp_path):
    root, validation, training = sources
    held = holdout_split(training, 0.25)[1]
    groups = validation_groups(validation, held, clips=8)
    fixed = {g.source: g for g in groups if g.part == FIXED}
    holdout = {g.source: g for g in groups if g.part == HOLDOUT}
    assert {s: len(g.clips) for s, g in fixed.items()} == {"val_a": 6, "val_b": 2}  # 8 in proportion 12 : 4
    assert set(holdout) == {"arms", "people"} and fixed["val_a"].kind == "robot" and holdout["people"].kind == "human"
    for spec in held:  # the holdout part is every clip of the held-out shards, none of the training shards
        name = spec.name.removesuffix("/holdout")
        listed = {(c.path, c.ordinal) for c in holdout[name].clips}
        assert listed == {(p, o) for p in spec.expand() for o in read_groups(p, set(range(10)))}
    train = holdout_split(training, 0.25)[0]
    trained = {p for spec in train for p in spec.expand()}
    assert not trained & {c.path for g in holdout.values() for c in g.clips}
    # drawn by a hash of the key: the same set when the shards are renamed and reordered on disk
    copy = tmp_path / "renamed"
    shutil.copytree(root / "val_a", copy)
    for i, path in enumerate(sorted(copy.glob("*.tar"))):
        path.rename(copy / f"z-{9 - i}.tar")
    again = validation_groups([dict(validation[0], shards=str(copy / "*.tar"))], [], clips=6)
    assert {c.key for c in again[0].clips} == {c.key for c in fixed["val_a"].clips}
    assert [c.index for g in groups if g.part == HOLDOUT for c in g.clips] == list(range(sum(
        len(g.clips) for g in holdout.values())))  # a clip's noise comes from its place in its part


def test_rank_batches_cover_each_group_once_with_equal_shapes_on_every_rank(sources):
    _, validation, _ = sources
    group = validation_groups(validation, [], clips=0)[0]  # 12 clips
    for world in (1, 2, 5):
        per_rank = [rank_batches(group, r, world, batch_size=2) for r in range(world)]
        assert len({tuple(len(b) for b in batches) for batches in per_rank}) == 1  # the SPMD rule
        scored = [c for batches in per_rank for b in batches for c in b if c is not None]
        assert sorted(c.index for c in scored) == [c.index for c in group.clips]


def _config(validation, training, *overrides):
    listing = lambda entries: "[" + ", ".join(  # noqa: E731
        f"{{name: {s['name']}, kind: {s['kind']}, shards: ['{s['shards']}']}}" for s in entries) + "]"
    return load_config(TOY, ["data.source=shards", f"data.sources={listing(training)}",
                             f"data.validation={listing(validation)}", "data.stats=[]", "data.holdout=0.25",
                             "train.micro_batch_size=3", "dist.device=cpu", *overrides])


def test_scores_are_per_clip_means_per_part_source_and_kind_on_any_rank_count(sources):
    _, validation, training = sources
    cfg = _config(validation, training, "data.val_clips=8")
    model = random_model().eval()
    one = Validator(cfg, model, torch.device("cpu"), "unused")
    metrics = one.losses(model)
    # one source's means, computed clip by clip with each clip's own noise
    group = next(g for g in one.groups if g.source == "val_a")
    losses = []
    for clip in group.clips:
        key, members, error = read_groups(clip.path, {clip.ordinal})[clip.ordinal]
        sample = validate(members, cfg.model, clip.kind, clip.path, key)
        noise = sample_noise(model, cfg.run.seed, VAL_STEP, 0, [clip.index], "cpu")
        with torch.no_grad():
            losses.append(model(collate([sample], "cpu"), noise=noise, action_path="joint", lambda_action=1.0))
    for term in ("loss_rgb", "loss_action", "loss_afd"):
        assert metrics[f"val/fixed/val_a/{term}"] == pytest.approx(
            sum(float(t[term]) for t in losses) / len(losses), rel=1e-5)
    assert metrics["val/fixed/val_a/clips"] == 6 and metrics["val/fixed/val_b/clips"] == 2
    assert metrics["val/holdout/arms/clips"] == 3 and metrics["val/holdout/people/clips"] == 2
    assert "val/fixed/val_b/loss_action" not in metrics and "val/all/human/loss_action" not in metrics
    assert metrics["val/fixed/robot/loss_rgb"] == metrics["val/fixed/val_a/loss_rgb"]  # the only robot source
    n_fixed, n_held = 6, 3
    assert metrics["val/all/robot/loss_action"] == pytest.approx(
        (n_fixed * metrics["val/fixed/robot/loss_action"] + n_held * metrics["val/holdout/robot/loss_action"]) / 9)

    # two ranks, each its share (padded with weight-0 rows): their sums add up to the one-process sums
    ranks = [Validator(cfg, model, torch.device("cpu"), "unused", rank=r, world_size=2) for r in range(2)]
    summed = sum(v.sums(model) for v in ranks)
    assert torch.allclose(summed, one.sums(model), rtol=1e-6)
    two = metric_rows(ranks[0].groups, summed[:-1].tolist())
    assert two == pytest.approx({k: v for k, v in metrics.items() if k.startswith("val/") and k not in
                                 ("val/bad_samples", "val/seconds")}, rel=1e-6)


def test_a_bad_clip_scores_with_weight_0_and_is_counted(sources, tmp_path):
    _, validation, training = sources
    broken = tmp_path / "broken"
    cfg = _config([dict(validation[1], shards=str(broken / "*.tar"))], training)
    model = random_model().eval()
    rng = np.random.default_rng(5)

    def rewrite(bad: int | None):
        with ShardWriter(broken / "val_b-%06d.tar", max_samples=4) as writer:
            for i in range(4):
                sample = make_sample(rng, "human")
                if i == bad:
                    sample["meta"]["source"] = "robot"  # a human stream reads it: the schema check fails
                writer.write(f"val_b-{i:04d}", sample)

    rewrite(None)
    validator = Validator(cfg, model, torch.device("cpu"), "unused")
    clean = validator.losses(model)
    assert clean["val/bad_samples"] == 0 and clean["val/fixed/val_b/clips"] == 4
    rewrite(2)  # the shard changes under a running validator: one clip is now bad
    damaged = validator.losses(model)
    assert damaged["val/bad_samples"] == 1 and damaged["val/fixed/val_b/clips"] == 3
    assert damaged["val/holdout/arms/clips"] == clean["val/holdout/arms/clips"]


def test_best_metric_names_a_metric_the_run_reports(sources):
    _, validation, training = sources
    for good in ("val/all/robot/loss_action", "val/fixed/val_a/loss_rgb", "val/holdout/arms/loss_action",
                 "val/holdout/human/loss_afd", "loss"):
        _config(validation, training, f"checkpoint.best_metric={good}")
    for bad in ("val_loss_action", "val/all/arms/loss_action", "val/fixed/arms/loss_rgb", "val/test/robot/loss_rgb",
                "val/all/robot/loss"):
        with pytest.raises(ConfigError, match="val/<part>/<name>/<term>"):
            _config(validation, training, f"checkpoint.best_metric={bad}")
    with pytest.raises(ConfigError, match="would be read as a validation metric"):
        _config(validation, [dict(training[0], name="robot")])
