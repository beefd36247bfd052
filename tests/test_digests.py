"""Content digests in one process: what DCP writes is hashed as written, a damaged file is named, a run's resume
sets a damaged checkpoint aside (never deleting it, never naming it best), old checkpoints still load, exports and
the offline checker. The same on 2 gloo ranks, through the trainer: tests/test_checkpoint_damage.py."""

from __future__ import annotations

import json
import logging

import pytest
import torch
import torch.distributed as dist

from awam_dist.config import CheckpointConfig
from awam_dist.distributed.checkpoint import BAD, BEST, Checkpointer, ObjectState, model_checkpoint
from awam_dist.distributed.verify import (
    COMPLETE,
    DamagedCheckpoint,
    content_problems,
    export_problems,
    refuse_damaged_export,
    seal,
    write_export_digests,
)
from awam_dist.distributed.digests import ALGORITHM, HashingStream
from awam_dist.files import xxh3_digest
from tools import verify_checkpoint


@pytest.fixture
def group(tmp_path):
    """A one-rank gloo process group (the checkpointer's barriers need one)."""
    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'store'}", rank=0, world_size=1)
    yield
    dist.destroy_process_group()


def save(run, step, score=None, **cfg):
    state = {"weights": torch.arange(50_000, dtype=torch.float32) * step}
    checkpointer = Checkpointer(run, CheckpointConfig(keep=10, best_metric="val", **cfg), rank=0, world_size=1,
                                config_yaml="run: {}\n")
    checkpointer.save(step, {"model": ObjectState(lambda: state, lambda s: None)}, score=score)
    checkpointer.close()
    return run / "checkpoints" / f"step_{step:08d}"


def damage(file, at=None, size=4096):
    """Overwrite ``size`` bytes of ``file`` at ``at`` (its middle by default): the same size, other content."""
    data = bytearray(file.read_bytes())
    at = len(data) // 2 if at is None else at
    data[at:at + size] = bytes(b ^ 0xA5 for b in data[at:at + size])
    file.write_bytes(bytes(data))


def test_every_file_is_hashed_as_written_into_complete_json(tmp_path, group):
    path = save(tmp_path, 4, score=1.0)
    meta = json.loads((path / COMPLETE).read_text())
    on_disk = {p.name for p in path.iterdir()} - {COMPLETE}
    assert meta["digests"]["algorithm"] == ALGORITHM and set(meta["digests"]["files"]) == on_disk == set(meta["files"])
    assert all(xxh3_digest(path / name) == value for name, value in meta["digests"]["files"].items())
    assert not list(path.glob("digests-rank_*"))  # folded into complete.json
    assert content_problems(path) == []


def test_async_saves_are_hashed_in_the_writing_thread(tmp_path, group):
    path = save(tmp_path, 2, async_save=True)
    assert content_problems(path) == [] and json.loads((path / COMPLETE).read_text())["digests"]["files"]


def test_the_hashing_stream_passes_every_byte_on_and_cannot_seek(tmp_path):
    with open(tmp_path / "f", "wb") as raw:
        stream = HashingStream(raw)
        stream.write(b"abc")
        stream.write(memoryview(bytearray(b"defg")))
        assert stream.tell() == 7 and not stream.seekable()
        with pytest.raises(OSError):
            stream.seek(0)
        digest = stream.hash.hexdigest()
    assert digest == xxh3_digest(tmp_path / "f")


@pytest.mark.parametrize("what", ["data", "metadata", "complete", "config"])
def test_a_damaged_file_is_named(tmp_path, group, what):
    path = save(tmp_path, 4)
    if what == "complete":  # still valid JSON: only its own digest shows the change
        meta = json.loads((path / COMPLETE).read_text())
        meta["digests"]["files"][".metadata"] = "0" * 32
        (path / COMPLETE).write_text(json.dumps(meta))
        expected = COMPLETE
    else:
        expected = {"data": "__0_0.distcp", "metadata": ".metadata", "config": "config.yaml"}[what]
        damage(path / expected, size=16 if what == "config" else 4096)
    problems = content_problems(path)
    assert len(problems) == 1 and problems[0].startswith(expected + ":"), problems
    with pytest.raises(ValueError, match=f"{path}.*{expected}"):
        model_checkpoint(path)  # what run.init_from, export and the policy loader read through
    with pytest.raises(ValueError, match="damaged"):
        model_checkpoint(tmp_path)  # a run directory's newest checkpoint


def states():
    """What save() wrote, to load into."""
    loaded = {}
    return loaded, {"model": ObjectState(lambda: {"weights": torch.zeros(50_000)}, loaded.update)}


def test_resume_sets_a_damaged_checkpoint_aside_and_falls_back(tmp_path, group, caplog):
    older, newer = save(tmp_path, 4, score=2.0), save(tmp_path, 8, score=1.0)
    assert json.loads((tmp_path / "checkpoints" / BEST).read_text())["checkpoint"] == newer.name
    damage(newer / "__0_0.distcp")
    checkpointer = Checkpointer(tmp_path, CheckpointConfig(best_metric="val"), rank=0, world_size=1)
    assert checkpointer.resolve("auto") == newer  # its shared files are sound: the data is checked as it loads
    loaded, to_load = states()
    with pytest.raises(DamagedCheckpoint, match="__0_0.distcp: its content differs") as damaged:
        checkpointer.load(newer, to_load)
    with caplog.at_level(logging.WARNING):
        assert checkpointer.fall_back(damaged.value) == older
    assert "step_00000008 failed verification" in caplog.text and "__0_0.distcp" in caplog.text
    aside = tmp_path / "checkpoints" / BAD / newer.name
    assert not newer.exists() and aside.is_dir()  # kept, out of the way
    assert "__0_0.distcp" in json.loads((aside / "bad.json").read_text())["problems"][0]
    assert json.loads((tmp_path / "checkpoints" / BEST).read_text())["checkpoint"] == older.name
    assert (tmp_path / "checkpoints" / "latest").read_text().strip() == older.name
    checkpointer.load(older, to_load)
    assert torch.equal(loaded["weights"], torch.arange(50_000, dtype=torch.float32) * 4)

    damage(older / ".metadata")  # a shared file: resolve itself sees it
    assert checkpointer.resolve("auto") is None  # nothing sound left: a fresh start, both kept aside
    assert not (tmp_path / "checkpoints" / BEST).exists()
    assert sorted(p.name for p in (tmp_path / "checkpoints" / BAD).iterdir()) == [older.name, newer.name]


def test_a_load_that_fails_on_damaged_bytes_reports_the_damage(tmp_path, group):
    path = save(tmp_path, 4)
    damage(path / "__0_0.distcp", at=0, size=64)  # the first item's zip header: DCP cannot read it
    with pytest.raises(DamagedCheckpoint, match="__0_0.distcp") as damaged:
        Checkpointer(tmp_path, CheckpointConfig(), rank=0, world_size=1).load(path, states()[1])
    assert damaged.value.__cause__ is not None  # DCP's own error, kept as the cause


def test_an_explicit_damaged_checkpoint_is_refused_with_the_file_named(tmp_path, group):
    older = save(tmp_path, 4)
    save(tmp_path, 8)
    damage(older / "__0_0.distcp")
    checkpointer = Checkpointer(tmp_path, CheckpointConfig(), rank=0, world_size=1)
    assert checkpointer.resolve(str(older)) == older
    with pytest.raises(DamagedCheckpoint) as damaged:
        checkpointer.load(older, states()[1])
    with pytest.raises(RuntimeError, match=r"cannot resume: run.resume=.* is damaged: .*step_00000004/__0_0\.distcp"):
        checkpointer.fall_back(damaged.value)
    assert older.is_dir() and not (tmp_path / "checkpoints" / BAD).exists()  # refused, not set aside
    newest = save(tmp_path, 12)
    damage(newest / ".metadata")
    with pytest.raises(RuntimeError, match=r"cannot resume: run.resume=.* is damaged: .*step_00000012/\.metadata"):
        checkpointer.resolve(str(newest))
    assert newest.is_dir()


def test_a_checkpoint_without_digests_still_loads_with_a_warning(tmp_path, group, caplog):
    path = save(tmp_path, 4)
    meta = json.loads((path / COMPLETE).read_text())
    (path / COMPLETE).write_text(json.dumps({k: meta[k] for k in ("step", "world_size", "files")}))  # the old format
    assert content_problems(path) is None
    with caplog.at_level(logging.WARNING):
        assert Checkpointer(tmp_path, CheckpointConfig(), rank=0, world_size=1).resolve("auto") == path
    assert "has no content digests" in caplog.text
    assert model_checkpoint(path) == path


def test_ranks_share_the_files_to_hash(tmp_path, group):
    path = save(tmp_path, 4)
    damage(path / "__0_0.distcp")
    meta = json.loads((path / COMPLETE).read_text())
    meta["digests"]["writers"]["__0_0.distcp"] = 1  # as if rank 1 of 2 had written it
    (path / COMPLETE).write_text(json.dumps(seal(meta)))
    assert content_problems(path, rank=0, world_size=2) == []  # rank 1's file, not rank 0's share
    assert content_problems(path, rank=1, world_size=2)[0].startswith("__0_0.distcp:")
    assert content_problems(path, rank=0, world_size=1)[0].startswith("__0_0.distcp:")  # one rank checks it all


def test_exports_carry_sha256sums(tmp_path, caplog):
    from safetensors.torch import save_file

    weights, config = tmp_path / "model.safetensors", tmp_path / "model.yaml"
    save_file({"w": torch.ones(1000)}, str(weights))
    config.write_text("model: {}\n")
    with caplog.at_level(logging.WARNING):
        refuse_damaged_export(weights)  # an export from before digests: a warning
    assert "model.sha256" in caplog.text and export_problems(weights) is None
    sums = write_export_digests(weights, config)
    assert sums.read_text().splitlines()[0].endswith("  model.safetensors")  # `sha256sum -c model.sha256` reads it
    assert export_problems(weights) == []
    damage(weights, size=8)
    assert export_problems(weights)[0].startswith(f"{weights}:")
    with pytest.raises(ValueError, match="model.safetensors"):
        refuse_damaged_export(weights)


def test_the_offline_checker_prints_one_line_per_bad_file(tmp_path, group, capsys):
    older, newer = save(tmp_path, 4), save(tmp_path, 8)
    assert verify_checkpoint.main([str(tmp_path)]) == 0
    damage(newer / "__0_0.distcp")
    damage(newer / ".metadata")
    assert verify_checkpoint.main([str(tmp_path)]) == 1
    bad = [line for line in capsys.readouterr().out.splitlines() if line.startswith("BAD")]
    assert bad == [f"BAD {newer}/.metadata: its content differs from the {ALGORITHM} digest written with it "
                   "(damaged since the save)",
                   f"BAD {newer}/__0_0.distcp: its content differs from the {ALGORITHM} digest written with it "
                   "(damaged since the save)"]
    assert verify_checkpoint.main([str(older)]) == 0
    assert verify_checkpoint.main([str(tmp_path / "nothing")]) == 2
