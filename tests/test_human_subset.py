"""Human-data scaling (data.human_subset, awam_dist/data/subset.py): a fixed, nested subset of every human
source's shards, read by the training data path, with robot sources and the micro-batch mix untouched."""

from __future__ import annotations

import pytest

from awam_dist.config import ConfigError, load_config
from awam_dist.data.sampler import HUMAN, ROBOT, batch_kinds
from awam_dist.data.shards import SampleStream, ShardSource
from awam_dist.data.subset import subset_shards, with_human_subset
from tests.conftest import TOY, random_model
from tests.test_shards import write_source

ROWS = (0.2, 0.4, 0.6, 0.8, 1.0)


def test_subsets_are_fixed_nested_and_sized():
    paths = [f"/data/human/part-{i:05d}.tar" for i in range(50)]
    subsets = {f: subset_shards(paths, f) for f in ROWS}
    assert [len(subsets[f]) for f in ROWS] == [10, 20, 30, 40, 50]
    for small, large in zip(ROWS, ROWS[1:]):
        assert set(subsets[small]) < set(subsets[large])
    assert subset_shards(list(reversed(paths)), 0.4) == subsets[0.4]  # the order of the listing does not matter
    moved = [p.replace("/data/", "/mnt/other/") for p in paths]  # nor where the corpus lies: file names rank it
    assert [p.rsplit("/", 1)[1] for p in subset_shards(moved, 0.4)] == [p.rsplit("/", 1)[1] for p in subsets[0.4]]
    assert subset_shards(paths[:3], 0.01) == subset_shards(paths[:3], 0.1) and len(subset_shards(paths[:3], 0.01)) == 1


def test_the_training_source_reads_only_the_subset_and_every_robot_shard(tmp_path):
    human, human_written = write_source(tmp_path, "human", HUMAN, shards=10, per_shard=2)
    robot, robot_written = write_source(tmp_path, "robot", ROBOT, shards=4, per_shard=2, seed=1)
    specs = {s.name: s for s in with_human_subset([human, robot], 0.4)}
    kept_human = specs["human"].expand()
    assert len(kept_human) == 4 and specs["robot"].expand() == sorted(str(p) for p in (tmp_path / "robot").glob("*"))

    for rank in range(2):  # the trainer's data path (ShardSource.from_config) opens the kept shards only
        cfg = load_config(TOY, ["train.micro_batch_size=2", "data.human_subset=0.4"])
        cfg.data.sources = [_source(human), _source(robot)]
        source = ShardSource.from_config(cfg, random_model(), rank, 2)
        assert source.streams[HUMAN].paths == {"human": kept_human}
        assert source.streams[ROBOT].paths == {"robot": specs["robot"].expand()}
        assert source.batch(0, 0, HUMAN, "cpu")["rgb"].shape[0] == 2
        source.close()
    seen = set()
    for rank in range(2):  # and its samples are the kept shards' clips, all of them
        stream = SampleStream([specs["human"]], rank, 2, 0, load_config(TOY).model)
        seen.update(sample["__key__"] for sample in (next(stream) for _ in range(40)))
        stream.close()
    kept_keys = set().union(*(_keys_of(p) for p in kept_human))
    assert len(kept_keys) == 8 and seen == kept_keys and kept_keys < set(human_written)
    assert len(robot_written) == 8


def test_the_mix_and_the_updates_stay_those_of_the_full_run():
    full = load_config(TOY)
    for fraction in ROWS[:-1]:
        row = load_config(TOY, [f"data.human_subset={fraction}"])
        assert row.train.steps == full.train.steps and row.data.robot_fraction == full.data.robot_fraction
        assert all(batch_kinds(0, s, row.train.grad_accum, row.data.robot_fraction)
                   == batch_kinds(0, s, full.train.grad_accum, full.data.robot_fraction) for s in range(50))
    for bad in ("0", "1.5"):
        with pytest.raises(ConfigError, match="data.human_subset"):
            load_config(TOY, [f"data.human_subset={bad}"])


def _source(entry: dict):
    from awam_dist.config import DataSourceConfig

    return DataSourceConfig(name=entry["name"], kind=entry["kind"], shards=[entry["shards"]])


def _keys_of(path: str) -> set[str]:
    import tarfile

    with tarfile.open(path) as tar:
        return {name.split(".", 1)[0] for name in tar.getnames()}
