"""Placements as data (awam_dist/data/sources/metaworld.py): the training, held-out, dev and test placements of a
task are pairwise disjoint by construction, read back from the built shards, and the closed loop refuses a
placement that the training shards hold."""

from __future__ import annotations

import io
import json
import os
import tarfile
from collections import defaultdict

import pytest

os.environ.setdefault("MUJOCO_GL", "osmesa")

from awam_dist.data.shard_format import iter_shard  # noqa: E402
from awam_dist.data.sources import metaworld as mw  # noqa: E402
from awam_dist.eval import metaworld_loop  # noqa: E402

TEST_EPISODES = 25  # per task: what the benchmark's test split holds at least


def shard_placements(data) -> dict[tuple[str, str], dict[int, str]]:
    """{(split, task): {episode index: placement}} from every clip's meta.json in the data set's shards."""
    found = defaultdict(dict)
    for path in sorted(data.glob("**/*.tar")):
        for _, _, members, error in iter_shard(str(path)):
            assert error is None
            meta = json.loads(members["meta.json"])
            held_out = path.parent.parent.name == "val"
            assert meta["split"] == ("val" if held_out else "train"), path
            placements = found[meta["split"], meta["task"]]
            assert placements.setdefault(meta["episode_index"], meta["placement"]) == meta["placement"]
    return found


def placements_of(seed: int, task: str, split: str, episodes: int) -> list[str]:
    """The placements of a split's first episodes, as the closed loop sets them (one environment, set to each
    episode's MT1 task in turn; no rendering)."""
    out, env = [], None
    for index in range(episodes):
        bench, variant, _, _ = mw.episode_seeds(seed, task, index, split)
        tasks = mw.benchmark(task, bench)
        env = env or tasks.train_classes[task]()
        env.set_task(tasks.train_tasks[variant])
        out.append(mw.placement_id(env))
    env.close()
    return out


def test_splits_share_no_placement_and_a_split_repeats_none(toy_data):
    """Read from the toy data set's shards: within each task the training and held-out episodes' placements are
    disjoint and none repeats within a split; the closed loop's dev and test placements (25 per task at the
    benchmark's evaluation seed 1000, and test episodes 25-49, what ``--first-episode 25`` scores) are disjoint from
    both and from each other."""
    built = shard_placements(toy_data)
    tasks = sorted({task for _, task in built})
    assert {split for split, _ in built} == {"train", "val"} and len(tasks) == 4
    for task in tasks:
        seen: dict[str, str] = {}
        for split in ("train", "val"):
            placements = list(built[split, task].values())
            assert len(set(placements)) == len(placements), (split, task)  # drawn without replacement
            for p in placements:
                assert seen.setdefault(p, split) == split, f"{task}: placement {p} in {seen[p]} and {split}"
        for split in metaworld_loop.EVAL_SPLITS:
            placements = placements_of(1000, task, split, TEST_EPISODES * (2 if split == "test" else 1))
            assert len(set(placements)) == len(placements)
            for p in placements:
                assert p not in seen, f"{task}: {split} placement {p} is a {seen[p]} one"
                seen[p] = split


def test_a_split_past_one_benchmark_takes_another_benchmark_and_every_placement_once():
    """50 placements per MT1 benchmark: episodes 0-49 of a split use each variant of one benchmark once, episode
    50 on a benchmark of its own; an unknown split is refused."""
    first = [mw.placement(0, "reach-v3", "test", i) for i in range(mw.PLACEMENTS)]
    assert len({bench for bench, _ in first}) == 1 and sorted(v for _, v in first) == list(range(mw.PLACEMENTS))
    assert mw.placement(0, "reach-v3", "test", mw.PLACEMENTS)[0] != first[0][0]
    assert mw.placement(0, "reach-v3", "dev", 0)[0] != first[0][0]
    with pytest.raises(ValueError, match="split must be one of"):
        mw.placement(0, "reach-v3", "holdout", 0)


def test_the_closed_loop_refuses_a_training_placement(toy_data, tmp_path):
    """training_placements reads the training shards (not the held-out ones); an episode on one of them is refused
    before it runs, and a data set whose clips record no placement must be rebuilt."""
    built = shard_placements(toy_data)
    training = metaworld_loop.training_placements(toy_data)
    assert training == {p for (split, _), eps in built.items() if split == "train" for p in eps.values()}
    task = "reach-v3"
    dev = placements_of(1000, task, "dev", 1)[0]
    settings = mw.RecordSettings(height=64, width=64)
    with pytest.raises(metaworld_loop.PlacementInTraining, match="training data holds"):
        metaworld_loop.run_episode(task, 0, 1000, None, settings, 5, 2, 4, "dev", training | {dev})
    with pytest.raises(ValueError, match="dev or test split"):
        metaworld_loop.run_episode(task, 0, 1000, None, settings, 5, 2, 4, "val")
    episode = metaworld_loop.run_episode(task, 0, 1000, None, settings, 5, 2, 4, "dev", training)
    assert episode["placement"] == dev and episode["split"] == "dev"

    old = tmp_path / "old"
    (old / "robot").mkdir(parents=True)
    shard = sorted((toy_data / "robot").glob("*.tar"))[0]
    with tarfile.open(shard) as src, tarfile.open(old / "robot" / shard.name, "w") as dst:
        for member in src.getmembers():
            data = src.extractfile(member).read()
            if member.name.endswith("meta.json"):
                meta = json.loads(data)
                meta.pop("placement")
                data = json.dumps(meta).encode()
                member.size = len(data)
            dst.addfile(member, io.BytesIO(data))
    with pytest.raises(SystemExit, match="record no placement"):
        metaworld_loop.training_placements(old)


def test_the_overfit_split_replays_the_training_placements(toy_data):
    """split "train" at the builder's seed is the overfit check: the closed loop's episode i is the data set's
    training episode i of the task (the same placement), and the refusal is not applied to it."""
    built = shard_placements(toy_data)
    seed = json.loads((toy_data / "build.json").read_text())["seed"]
    for (split, task), episodes in built.items():
        if split == "train":
            assert placements_of(seed, task, metaworld_loop.OVERFIT_SPLIT, len(episodes)) == [
                episodes[i] for i in sorted(episodes)]
