"""Shard format, writer, statistics and the per-rank sample streams (awam_dist.data.shards / schema).

Every test writes tiny shards of the toy model's shapes into a temporary directory.
"""

from __future__ import annotations

import io
import json
import logging
import pickle
import tarfile
from pathlib import Path

import numpy as np
import pytest
import torch

from awam_dist.data.sampler import HUMAN, ROBOT
from awam_dist.data.schema import BadSample, validate
from awam_dist.data.shard_format import ShardWriter, encode_sample
from awam_dist.data.shards import SampleStream, ShardSource, TooManyBadSamples
from awam_dist.data.specs import DataSourceError
from awam_dist.data.stats import StatsError, compute_stats, load_stats, write_stats
from awam_dist.data.synthetic import random_shard_sample, sample_noise
from tests.conftest import random_model, toy_config

CFG = toy_config("train.micro_batch_size=2")
M = CFG.model


def make_sample(rng: np.random.Generator, kind: str, dataset: str = "toy", afd_dtype=np.uint8,
                text_len: int | None = None) -> dict:
    return random_shard_sample(rng, M, kind, dataset, afd_dtype, text_len)


def write_source(root: Path, name: str, kind: str, shards: int, per_shard: int, seed: int = 0,
                 dataset: str = "toy") -> tuple[dict, dict]:
    """``shards`` shards of ``per_shard`` samples; returns the source entry and {key: sample written}."""
    rng = np.random.default_rng(seed)
    written = {}
    with ShardWriter(root / name / f"{name}-%06d.tar", max_samples=per_shard) as writer:
        for i in range(shards * per_shard):
            key = f"{name}-{i:04d}"
            written[key] = make_sample(rng, kind, dataset)
            writer.write(key, written[key])
    return {"name": name, "kind": kind, "shards": str(root / name / "*.tar"), "weight": 1.0}, written


def first_epoch_keys(stream) -> list[str]:
    """The keys a stream yields before it starts its second pass over the shards."""
    seen = []
    while (sample := next(stream))["__epoch__"] == 0:
        seen.append(sample["__key__"])
    return seen


def take(stream, n: int) -> list[dict]:
    return [next(stream) for _ in range(n)]


def keys(samples) -> list[str]:
    return [s["__key__"] for s in samples]


class Evil:
    """Unpickling this creates the file ``path`` (stands for arbitrary code run by a pickle)."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return open, (self.path, "w")


def object_array_npy(path) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.array([Evil(path)], dtype=object), allow_pickle=True)
    return buffer.getvalue()


# ------------------------------------------------------------------------------------------------------------------

def test_round_trip_and_writer(tmp_path):
    rng = np.random.default_rng(1)
    written = {f"s{i}": make_sample(rng, ROBOT, afd_dtype=np.uint8 if i % 2 else np.float16) for i in range(7)}
    with ShardWriter(tmp_path / "r-%06d.tar", max_samples=3) as writer:
        for key, sample in written.items():
            writer.write(key, sample)
    assert [Path(p).name for p in writer.paths] == ["r-000000.tar", "r-000001.tar", "r-000002.tar"]
    assert not list(tmp_path.glob("*.tmp"))
    source = {"name": "r", "kind": ROBOT, "shards": str(tmp_path / "*.tar")}
    stream = SampleStream([source], 0, 1, 0, M, buffer_size=1)
    seen = {s["__key__"]: s for s in take(stream, 7)}
    assert sorted(seen) == sorted(written)
    for key, sample in written.items():
        got = seen[key]
        assert got["meta"] == sample["meta"]
        for name in ("rgb", "heat", "text", "state", "action"):
            assert got[name].dtype == torch.float32
            assert torch.equal(got[name], torch.from_numpy(sample[name].astype(np.float32))), name
        afd = sample["afd"].astype(np.float32) / (255.0 if sample["afd"].dtype == np.uint8 else 1.0)
        assert torch.equal(got["afd"], torch.from_numpy(afd))
        assert 0 <= got["afd"].min() and got["afd"].max() <= 1
    assert stream.bad_samples == 0
    again = ShardWriter(tmp_path / "x" / "x-%06d.tar")
    again.write("s0", written["s0"])
    with pytest.raises(ValueError, match="was written before"):
        again.write("s0", written["s0"])
    with pytest.raises(ValueError, match="without '.'"):
        again.write("s.1", written["s1"])
    again.close()


def test_validate_names_member_shard_and_key():
    rng = np.random.default_rng(2)
    good = encode_sample(make_sample(rng, ROBOT))
    assert set(validate(good, M, ROBOT, "a.tar", "k")) == {"meta", "rgb", "heat", "afd", "text", "state", "action"}
    human = validate(good | {"meta.json": json.dumps({**json.loads(good["meta.json"]), "source": "human"}).encode()},
                     M, HUMAN, "a.tar", "k")
    assert "action" not in human and "state" not in human
    stage2 = {k: v for k, v in good.items() if k not in ("afd.npy", "heat.npy")}
    assert "afd" not in validate(stage2, M, ROBOT, "a.tar", "k", affordance_optional=True)
    cases = {
        "missing": ({k: v for k, v in good.items() if k != "text.npy"}, "member 'text.npy'.*missing"),
        "shape": (good | encode_sample({"rgb": np.zeros((3, 5, 4, 4), np.float16)}), "member 'rgb.npy'.*shape"),
        "dtype": (good | encode_sample({"heat": np.zeros((16, 3, 4, 4), np.int32)}), "member 'heat.npy'.*dtype"),
        "nan": (good | encode_sample({"action": np.full((12, 7), np.nan, np.float32)}), "'action.npy'.*NaN"),
        "inf": (good | encode_sample({"state": np.full(7, np.inf)}), "'state.npy'.*NaN or inf"),
        "range": (good | encode_sample({"afd": np.full((12, 64, 64), 1.5, np.float16)}), "'afd.npy'.*values"),
        "text": (good | encode_sample({"text": np.zeros((33, 32), np.float32)}), "'text.npy'.*length 33"),
        "kind": (good, "meta says source 'robot'"),
        "stage2": (stage2, "member 'afd.npy'.*missing"),
        "pickle": (good | {"extra.pyd": pickle.dumps(1)}, "member 'extra.pyd'.*not accepted"),
        "meta": (good | {"meta.json": b'{"source": "robot"}'}, "member 'meta.json'.*'dataset' is missing"),
    }
    for name, (sample, match) in cases.items():
        kind = HUMAN if name == "kind" else ROBOT
        with pytest.raises(BadSample, match=match) as info:
            validate(sample, M, kind, "shard-7.tar", "key-3")
        assert "sample 'key-3' in shard shard-7.tar" in str(info.value), name


def test_stats_applied_on_load(tmp_path):
    source, written = write_source(tmp_path, "r", ROBOT, 1, 4, dataset="toy")
    actions = np.stack([s["action"] for s in written.values()])
    states = np.stack([s["state"] for s in written.values()])
    entry = compute_stats(actions, states)
    entry["state"]["std"][2] = 0.0  # a constant dimension is only centred
    write_stats(tmp_path / "r" / "stats.json", {"toy": entry})
    loaded = load_stats(tmp_path / "r" / "stats.json")
    assert loaded["toy"]["count"] == 4
    stream = SampleStream([source], 0, 1, 0, M, stats=str(tmp_path / "r" / "stats.json"), buffer_size=1)
    epoch = take(stream, 4)
    assert sorted(keys(epoch)) == sorted(written)
    for sample in epoch:
        raw = written[sample["__key__"]]
        mean, std = np.array(entry["state"]["mean"]), np.array(entry["state"]["std"])
        want_state = (raw["state"] - mean) / np.where(std < 1e-6, 1.0, std)
        want_action = (raw["action"] - np.array(entry["action"]["mean"])) / np.array(entry["action"]["std"])
        torch.testing.assert_close(sample["state"], torch.tensor(want_state, dtype=torch.float32))
        torch.testing.assert_close(sample["action"], torch.tensor(want_action, dtype=torch.float32))
    pooled = torch.stack([s["action"] for s in epoch]).reshape(-1, 7)
    torch.testing.assert_close(pooled.mean(0), torch.zeros(7), atol=1e-5, rtol=0)
    with pytest.raises(StatsError, match="data set 'toy'"):
        next(SampleStream([source], 0, 1, 0, M, stats={"other": entry}))


@pytest.mark.parametrize("shards,per_shard,workers", [(8, 3, 0), (8, 3, 2), (2, 6, 2)])
def test_ranks_and_workers_see_disjoint_samples_covering_an_epoch(tmp_path, shards, per_shard, workers):
    # (2, 6, 2): fewer shards than the 4 readers, so the split is by sample
    source, written = write_source(tmp_path, "h", HUMAN, shards, per_shard)
    epoch0 = []
    for rank in range(2):
        stream = SampleStream([source], rank, 2, 5, M, num_workers=workers, buffer_size=3)
        epoch0 += [s["__key__"] for s in take(stream, 48) if s["__epoch__"] == 0]
        stream.close()
    assert len(epoch0) == len(set(epoch0)), "a sample was read twice within epoch 0"
    assert sorted(epoch0) == sorted(written)


def test_deterministic_for_a_seed(tmp_path):
    a, _ = write_source(tmp_path, "a", HUMAN, 3, 4, seed=1)
    b, _ = write_source(tmp_path, "b", HUMAN, 2, 4, seed=2)
    first = keys(take(SampleStream([a, b], 0, 1, 7, M, buffer_size=4), 60))
    assert first == keys(take(SampleStream([a, b], 0, 1, 7, M, buffer_size=4), 60))
    assert first != keys(take(SampleStream([a, b], 0, 1, 8, M, buffer_size=4), 60))
    assert len(set(first[:24])) > 12  # shuffled across shards and sources, not one shard at a time


@pytest.mark.parametrize("workers", [0, 2])
def test_resume_from_state_continues_exactly(tmp_path, workers):
    a, _ = write_source(tmp_path, "a", ROBOT, 4, 3, seed=1)
    b, _ = write_source(tmp_path, "b", ROBOT, 3, 3, seed=2)
    straight = SampleStream([a, b], 1, 2, 3, M, num_workers=workers, buffer_size=4)
    take(straight, 23)  # odd: the resumed loader must start with worker 1
    state = json.loads(json.dumps(straight.state_dict()))  # plain types only
    expected = take(straight, 30)
    straight.close()
    resumed = SampleStream([a, b], 1, 2, 3, M, num_workers=workers, buffer_size=4)
    resumed.load_state_dict(state)
    got = take(resumed, 30)
    resumed.close()
    assert keys(got) == keys(expected)
    for x, y in zip(got, expected):
        assert torch.equal(x["rgb"], y["rgb"]) and torch.equal(x["action"], y["action"])
    fresh = SampleStream([a, b], 1, 2, 3, M, num_workers=workers, buffer_size=4)
    assert keys(take(fresh, 30)) != keys(expected)
    fresh.close()
    other_world = SampleStream([a, b], 1, 3, 3, M, num_workers=workers, buffer_size=4)
    with pytest.raises(ValueError, match="world_size"):
        other_world.load_state_dict(state)
    other_world.restart(10)
    again = SampleStream([a, b], 1, 3, 3, M, num_workers=workers, buffer_size=4)
    again.restart(10)
    assert keys(take(other_world, 8)) == keys(take(again, 8))
    other_world.close()
    again.close()


def test_mixing_by_weight(tmp_path):
    a, _ = write_source(tmp_path, "a", HUMAN, 2, 4, seed=1)
    b, _ = write_source(tmp_path, "b", HUMAN, 2, 4, seed=2)
    a["weight"], b["weight"] = 3.0, 1.0
    drawn = [s["__source__"] for s in take(SampleStream([a, b], 0, 1, 0, M, buffer_size=2), 2000)]
    assert abs(drawn.count("a") / len(drawn) - 0.75) < 0.03


def test_bad_inputs_are_skipped_counted_and_never_unpickled(tmp_path, caplog):
    marker = tmp_path / "pwned"
    probe = tmp_path / "probe"  # the payloads really do run code when unpickled
    pickle.loads(pickle.dumps(Evil(probe)))
    assert probe.exists()
    probe.unlink()
    np.load(io.BytesIO(object_array_npy(probe)), allow_pickle=True)
    assert probe.exists()

    rng = np.random.default_rng(3)
    good = lambda: make_sample(rng, HUMAN)  # noqa: E731
    broken = {
        "undecodable": {**good(), "rgb.npy": b"this is not an npy file"},
        "missing": {k: v for k, v in good().items() if k != "text"},
        "shape": {**good(), "rgb": np.zeros((16, 4, 4, 4), np.float16)},
        "nan": {**good(), "heat": np.full((16, 3, 4, 4), np.nan, np.float32)},
        "pickle": {**good(), "evil.pickle": pickle.dumps(Evil(marker))},
        "pyd": {**good(), "evil.pyd": pickle.dumps(Evil(marker))},
        "objectnpy": {**good(), "rgb.npy": object_array_npy(marker)},
        "kind": {**good(), "meta": {**good()["meta"], "source": "robot"}},
    }
    expected_good, expected_bad = [], {}
    first = str(tmp_path / "h" / "h-000000.tar")
    with ShardWriter(tmp_path / "h" / "h-%06d.tar", max_samples=100) as writer:
        for i, (name, sample) in enumerate(broken.items()):
            writer.write(f"good{i}", good())
            expected_good.append(f"good{i}")
            writer.write(f"bad{i}{name}", sample)
            expected_bad[f"bad{i}{name}"] = first
        writer.write("goodlast", good())
        expected_good.append("goodlast")
    with ShardWriter(tmp_path / "h" / "h-%06d.tar", max_samples=100, start_index=1) as writer:
        for i in range(3):
            writer.write(f"trunc{i}", good())
    truncated = writer.paths[0]
    with tarfile.open(truncated) as tar:
        cut = tar.getmember("trunc2.afd.npy").offset_data + 100
    Path(truncated).write_bytes(Path(truncated).read_bytes()[:cut])  # into the last sample's data
    expected_good += ["trunc0", "trunc1"]
    expected_bad["trunc2"] = truncated
    with ShardWriter(tmp_path / "h" / "h-%06d.tar", max_samples=100, start_index=2) as writer:
        for i in range(3):
            writer.write(f"cut{i}", good())
    cut_at_member = writer.paths[0]
    with tarfile.open(cut_at_member) as tar:
        cut = tar.getmember("cut2.meta.json").offset  # a member boundary: tarfile alone sees a shorter, valid tar
    Path(cut_at_member).write_bytes(Path(cut_at_member).read_bytes()[:cut])
    expected_good += ["cut0", "cut1"]
    expected_bad["cut2"] = cut_at_member

    source = {"name": "h", "kind": HUMAN, "shards": str(tmp_path / "h" / "*.tar")}
    stream = SampleStream([source], 0, 1, 0, M, max_bad_in_a_row=3, buffer_size=1)
    with caplog.at_level(logging.WARNING, logger="awam_dist.data.shards"):
        seen = first_epoch_keys(stream)
    assert sorted(seen) == sorted(expected_good)
    assert not marker.exists(), "a pickle payload ran"
    messages = [r.getMessage() for r in caplog.records if "bad human sample" in r.getMessage()]
    assert stream.bad_samples == len(messages) >= len(expected_bad)
    for key, shard in expected_bad.items():
        assert any(f"sample '{key}' in shard {shard}" in m for m in messages), key
    assert not any(f"'{key}'" in m for m in messages for key in expected_good)
    assert any("truncated" in m and "trunc2" in m for m in messages)
    assert any("end-of-archive" in m and "cut2" in m for m in messages)
    take(stream, 10)  # and it goes on
    assert not marker.exists()


def test_too_many_bad_in_a_row_stops(tmp_path):
    rng = np.random.default_rng(4)
    with ShardWriter(tmp_path / "h-%06d.tar") as writer:
        for i in range(4):
            writer.write(f"bad{i}", {**make_sample(rng, HUMAN), "rgb.npy": b"garbage"})
        writer.write("good", make_sample(rng, HUMAN))
    stream = SampleStream([{"name": "h", "kind": HUMAN, "shards": str(tmp_path / "*.tar")}], 0, 1, 0, M,
                          max_bad_in_a_row=3, buffer_size=1)
    with pytest.raises(TooManyBadSamples, match="3 bad human samples in a row.*bad2"):
        next(stream)


def test_unreadable_source_names_the_path(tmp_path):
    missing = str(tmp_path / "nothing" / "*.tar")
    with pytest.raises(DataSourceError, match="matches no file") as info:
        SampleStream([{"name": "x", "kind": HUMAN, "shards": missing}], 0, 1, 0, M)
    assert missing in str(info.value)
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "a.tar").write_bytes(b"not a tar archive" * 100)
    (tmp_path / "junk" / "b.tar").write_bytes(b"")
    stream = SampleStream([{"name": "junk", "kind": HUMAN, "shards": str(tmp_path / "junk" / "*.tar")}], 0, 1, 0, M)
    with pytest.raises(DataSourceError, match="none of its shards is readable") as info:
        next(stream)
    assert str(tmp_path / "junk" / "a.tar") in str(info.value) and str(tmp_path / "junk" / "b.tar") in str(info.value)
    assert stream.bad_shards == 2


def test_shard_source_batches_feed_the_model(tmp_path):
    human, _ = write_source(tmp_path, "h", HUMAN, 2, 3, seed=1)
    robot, written = write_source(tmp_path, "r", ROBOT, 2, 3, seed=2)
    write_stats(tmp_path / "stats.json", {"toy": compute_stats(np.stack([s["action"] for s in written.values()]),
                                                               np.stack([s["state"] for s in written.values()]))})
    model = random_model()
    source = ShardSource(CFG, model, 1, 2, [human, robot], stats=str(tmp_path / "stats.json"))
    shapes = model.shapes()
    for micro, kind in enumerate([HUMAN, ROBOT]):
        batch = source.batch(3, micro, kind, torch.device("cpu"))
        noise = batch.pop("noise")
        expected_noise = sample_noise(model, CFG.run.seed, 3, micro, range(2, 4), "cpu")
        assert all(torch.equal(noise[k], expected_noise[k]) for k in expected_noise)
        assert batch["rgb"].shape == (2, M.latent_channels, M.history_slots + M.future_slots, 4, 4)
        assert batch["afd"].shape == (2, *shapes["fields"]) and batch["heat"].shape == (2, *shapes["heat"])
        assert batch["text"].shape[:2] == batch["text_mask"].shape and batch["text_mask"].dtype == torch.bool
        lengths = batch["text_mask"].sum(1)
        assert lengths.max() == batch["text"].shape[1]
        assert torch.equal(batch["text_mask"], batch["text"].abs().sum(-1) > 0)  # real tokens are nonzero here
        assert ("action" in batch) == ("state" in batch) == (kind == ROBOT)
        if kind == ROBOT:
            assert batch["action"].shape == (2, *shapes["action"]) and batch["state"].shape == (2, *shapes["state"])
        terms = model.loss(batch, noise=noise)
        assert torch.isfinite(terms["loss"]) and ("loss_action" in terms) == (kind == ROBOT)
    state = json.loads(json.dumps(source.state_dict()))
    after = source.batch(4, 0, ROBOT, torch.device("cpu"))
    resumed = ShardSource(CFG, model, 1, 2, [human, robot], stats=str(tmp_path / "stats.json"))
    resumed.load_state_dict(state)
    again = resumed.batch(4, 0, ROBOT, torch.device("cpu"))
    assert all(torch.equal(after[k], again[k]) for k in ("rgb", "afd", "action", "state", "text"))
    assert resumed.cursor == source.cursor == 3 and resumed.bad_samples == 0
    only_human = ShardSource.from_config(
        toy_config("train.micro_batch_size=2", "data.source=shards", "data.robot_fraction=0.0",
                   f"data.sources=[{{name: h, kind: human, shards: ['{human['shards']}']}}]"), model, 0, 1)
    assert list(only_human.streams) == [HUMAN]
    assert only_human.batch(0, 0, HUMAN, torch.device("cpu"))["rgb"].shape[0] == 2
    with pytest.raises(DataSourceError, match="no data source has kind 'robot'"):
        only_human.batch(0, 0, ROBOT, torch.device("cpu"))


# ------------------------------------------------------------------------------------------- shards from URLs

@pytest.fixture
def http_root(tmp_path):
    """(directory, base URL) of an HTTP server on 127.0.0.1 serving ``tmp_path / 'www'``; it stops after the test
    (and on its own after 10 minutes at the latest)."""
    import functools
    import threading
    from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer

    class Quiet(SimpleHTTPRequestHandler):
        def log_message(self, *args):
            pass

    root = tmp_path / "www"
    root.mkdir()
    server = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(Quiet, directory=str(root)))
    server.daemon_threads = True
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    stop = threading.Timer(600, server.shutdown)
    stop.daemon = True
    stop.start()
    try:
        yield root, f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        stop.cancel()
        server.shutdown()
        server.server_close()
        thread.join(10)


def url_source(local: dict, transport: str, base: str = "") -> dict:
    """The source ``local`` (a glob over ``<dir>/<name>-NNNNNN.tar``) as URLs of ``transport`` with a {a..b} range."""
    paths = sorted(Path(p) for p in __import__("glob").glob(local["shards"]))
    first, last = paths[0].stem.rsplit("-", 1)[1], paths[-1].stem.rsplit("-", 1)[1]
    name = paths[0].stem.rsplit("-", 1)[0]
    if transport == "pipe":
        pattern = f"pipe:cat {paths[0].parent}/{name}-{{{first}..{last}}}.tar"
    else:
        pattern = f"{base}/{paths[0].parent.name}/{name}-{{{first}..{last}}}.tar"
    return {**local, "shards": pattern}


@pytest.mark.parametrize("transport,workers", [("pipe", 0), ("http", 2)])
def test_url_shards_read_and_resume_like_local_files(http_root, transport, workers):
    www, base = http_root
    local, _ = write_source(www, "r", ROBOT, 4, 3, seed=1)
    remote = url_source(local, transport, base)
    assert SampleStream([remote], 0, 1, 0, M).paths["r"][0] == (
        f"pipe:cat {www}/r/r-000000.tar" if transport == "pipe" else f"{base}/r/r-000000.tar")
    straight = SampleStream([remote], 1, 2, 3, M, num_workers=workers, buffer_size=4)
    first = take(straight, 9)
    state = json.loads(json.dumps(straight.state_dict()))
    expected = take(straight, 12)
    straight.close()
    on_disk = SampleStream([local], 1, 2, 3, M, num_workers=workers, buffer_size=4)
    assert keys(take(on_disk, 21)) == keys(first + expected)  # same split, shuffle and order as the local glob
    on_disk.close()
    resumed = SampleStream([remote], 1, 2, 3, M, num_workers=workers, buffer_size=4)
    resumed.load_state_dict(state)
    got = take(resumed, 12)
    resumed.close()
    assert keys(got) == keys(expected)
    assert all(torch.equal(x["rgb"], y["rgb"]) and torch.equal(x["action"], y["action"]) for x, y in zip(got, expected))


@pytest.mark.parametrize("transport", ["pipe", "http"])
def test_bad_url_shards_are_counted(http_root, transport, caplog):
    www, base = http_root
    rng = np.random.default_rng(5)
    with ShardWriter(www / "h" / "h-%06d.tar", max_samples=3) as writer:
        for i in range(9):
            sample = make_sample(rng, HUMAN)
            if i == 1:
                sample["heat"] = np.full((16, 3, 4, 4), np.nan, np.float32)
            writer.write(f"h{i}", sample)
    cut = writer.paths[2]
    with tarfile.open(cut) as tar:
        end = tar.getmember("h8.meta.json").offset  # at a member boundary: only the end marker tells
    Path(cut).write_bytes(Path(cut).read_bytes()[:end])
    # shard 3 does not exist: curl gets 404, cat exits 1
    source = {"name": "h", "kind": HUMAN, "shards": (f"pipe:cat {www}/h/h-{{000000..000003}}.tar" if transport == "pipe"
                                                     else f"{base}/h/h-{{000000..000003}}.tar")}
    stream = SampleStream([source], 0, 1, 0, M, buffer_size=1)
    with caplog.at_level(logging.WARNING, logger="awam_dist.data.shards"):
        seen = first_epoch_keys(stream)
    assert sorted(seen) == [f"h{i}" for i in (0, 2, 3, 4, 5, 6, 7)]
    assert stream.bad_samples == 2 and stream.bad_shards == 1
    messages = [r.getMessage() for r in caplog.records]
    assert any("'h1'" in m and "heat.npy" in m and "NaN" in m for m in messages)
    assert any("'h8'" in m and "end-of-archive" in m for m in messages)
    assert any("unreadable shard" in m and "h-000003.tar" in m for m in messages)


def test_fsspec_urls_glob_and_read(tmp_path):
    fsspec = pytest.importorskip("fsspec")
    local, written = write_source(tmp_path, "m", HUMAN, 3, 2, seed=4)
    fs = fsspec.filesystem("memory")
    for path in sorted(Path(tmp_path / "m").glob("*.tar")):
        fs.pipe(f"/awam-test/m/{path.name}", path.read_bytes())
    try:
        stream = SampleStream([{**local, "shards": "memory://awam-test/m/*.tar"}], 0, 1, 0, M, buffer_size=1)
        assert [Path(p).name for p in stream.paths["m"]] == ["m-000000.tar", "m-000001.tar", "m-000002.tar"]
        assert all(p.startswith("memory://") for p in stream.paths["m"])
        got = take(stream, 6)
        assert sorted(keys(got)) == sorted(written)
        assert keys(got) == keys(take(SampleStream([local], 0, 1, 0, M, buffer_size=1), 6))
        with pytest.raises(DataSourceError, match="matches no file"):
            SampleStream([{**local, "shards": "memory://awam-test/none/*.tar"}], 0, 1, 0, M)
    finally:
        fs.rm("/awam-test", recursive=True)


@pytest.mark.slow
def test_training_on_url_shards_resumes_exactly_on_two_ranks(http_root):
    """Robot shards through ``pipe:cat``, human shards from the loopback HTTP server; 2 gloo ranks, 2 workers each."""
    from tests.launch import straight_and_resumed
    from tests.test_engine import BASE, rows

    www, base = http_root
    human, _ = write_source(www, "human", HUMAN, shards=4, per_shard=6, seed=2)
    rng = np.random.default_rng(1)
    with ShardWriter(www / "robot" / "robot-%06d.tar", max_samples=6) as writer:
        for i in range(24):
            sample = make_sample(rng, ROBOT)
            if i % 6 == 0:  # the first sample of every shard is bad
                sample["rgb"][0, 0, 0, 0] = np.nan
            writer.write(f"robot-{i:04d}", sample)
    robot = url_source({"shards": str(www / "robot" / "*.tar")}, "pipe")["shards"]
    human = url_source(human, "http", base)["shards"]
    args = (*BASE, "train.steps=6", "checkpoint.every=3", "train.micro_batch_size=1", "data.shuffle_buffer=4",
            "data.num_workers=2", "data.source=shards", "data.stats=[]",
            f"data.sources=[{{name: arms, kind: robot, shards: ['{robot}']}}, "
            f"{{name: people, kind: human, shards: ['{human}']}}]")
    straight, _ = straight_and_resumed(www.parent, *args, stop_at=3)
    assert rows(straight)[-1]["bad_samples"] >= 1 and all(r["loss"] is not None for r in rows(straight))


@pytest.mark.parametrize("workers", [0, 2])
def test_batches_collated_by_the_reader_stay_compact_until_the_device(tmp_path, workers):
    robot, written = write_source(tmp_path, "r", ROBOT, 4, 3, seed=6)
    stream = SampleStream([robot], 0, 1, 0, M, num_workers=workers, batch_size=3, buffer_size=2)
    host = next(stream)
    stream.close()
    assert host["rgb"].dtype == torch.float16 and host["text"].dtype == torch.float16
    assert host["afd"].dtype == torch.uint8 and host["heat"].dtype == torch.float32
    assert host["action"].dtype == host["state"].dtype == torch.float32 and host["rgb"].shape[0] == 3

    model = random_model()
    source = ShardSource(CFG, model, 0, 1, [robot], num_workers=workers, buffer_size=2, compact=True)
    batch = source.batch(0, 0, ROBOT, torch.device("cpu"))
    assert all(batch[k].dtype == torch.float32 for k in ("rgb", "afd", "heat", "text", "action", "state"))
    assert source.wait_s > 0
    decoded_on_host = ShardSource(CFG, model, 0, 1, [robot], num_workers=workers, buffer_size=2, compact=False)
    on_host = decoded_on_host.batch(0, 0, ROBOT, torch.device("cpu"))
    assert all(torch.equal(batch[k], on_host[k]) for k in ("rgb", "afd", "heat", "text", "text_mask", "action", "state"))
    decoded_on_host.close()
    # the same values as decoding each sample to float32 on the host (samples are recognised by their rgb)
    for i in range(2):
        match = [k for k, s in written.items() if torch.equal(torch.from_numpy(s["rgb"].astype(np.float32)),
                                                              batch["rgb"][i])]
        assert len(match) == 1
        raw = written[match[0]]
        assert torch.equal(batch["afd"][i], torch.from_numpy(raw["afd"].astype(np.float32) / 255.0))
        n = raw["text"].shape[0]
        assert torch.equal(batch["text"][i, :n], torch.from_numpy(raw["text"].astype(np.float32)))
        assert not batch["text_mask"][i, n:].any() and batch["text_mask"][i, :n].all()

    # a prefetched batch is not part of the saved position: a source resumed from it serves that batch first
    source.prefetch(0, 1, ROBOT, torch.device("cpu"))
    state = json.loads(json.dumps(source.state_dict()))
    ahead = source.batch(0, 1, ROBOT, torch.device("cpu"))
    with pytest.raises(RuntimeError, match="was prefetched"):
        source.prefetch(1, 0, ROBOT, torch.device("cpu"))
        source.batch(1, 1, ROBOT, torch.device("cpu"))
    source.close()
    resumed = ShardSource(CFG, model, 0, 1, [robot], num_workers=workers, buffer_size=2, compact=True)
    resumed.load_state_dict(state)
    again = resumed.batch(0, 1, ROBOT, torch.device("cpu"))
    resumed.close()
    assert all(torch.equal(ahead[k], again[k]) for k in ("rgb", "afd", "heat", "text", "action", "state"))
    assert resumed.cursor == 2
