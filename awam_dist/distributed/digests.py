"""Content digests of checkpoint files, computed while DCP writes them and checked before a checkpoint is trusted.

The digest is xxHash's XXH3-128 (the ``xxhash`` package): about 13 GiB/s on one core of the 2-core
machine, against 1.4 for SHA-256 and 0.7 for BLAKE2b (``tools/bench_digest.py``). It detects damage
(bit rot, a bad copy between file systems, a torn write), not tampering: checkpoints are trusted
files of one's own runs (docs/engine.md, "Content digests").

:class:`DigestingWriter` is DCP's ``FileSystemWriter`` whose streams hash every byte on its way to
the file, so a save pays no second read; it runs wherever DCP runs the write (for an async save, its
background thread). Each rank leaves ``digests-rank_<r>.json`` in the checkpoint directory; the
checkpointer folds them into ``complete.json`` when it publishes the checkpoint.
"""

from __future__ import annotations

import io
import json
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import xxhash
from torch.distributed.checkpoint import FileSystemWriter
from torch.distributed.checkpoint.filesystem import FileSystem

from awam_dist.files import write_text_atomically
from awam_dist.files import xxh3_digest as file_digest

ALGORITHM = "xxh3_128"
RANK_FILE = "digests-rank_{rank:05d}.json"  # one rank's digests, until the checkpoint is published


def new_hash():
    return xxhash.xxh3_128()


def bytes_digest(data: bytes) -> str:
    return xxhash.xxh3_128_hexdigest(data)


class HashingStream(io.RawIOBase):
    """A write-only binary stream that hashes what it passes on to ``raw``; it cannot seek, so the hash is the
    file's content (DCP writes each file front to back)."""

    def __init__(self, raw):
        super().__init__()
        self.raw, self.hash = raw, new_hash()

    def writable(self) -> bool:
        return True

    def write(self, data) -> int:
        view = memoryview(data).cast("B")
        written = self.raw.write(view)
        if written != len(view):  # a raw stream may take part of a buffer; DCP's files are buffered
            raise OSError(f"short write: {written} of {len(view)} bytes")
        self.hash.update(view)
        return written

    def tell(self) -> int:
        return self.raw.tell()

    def seekable(self) -> bool:
        return False

    def fileno(self) -> int:
        return self.raw.fileno()

    def flush(self) -> None:
        self.raw.flush()


class DigestingFileSystem(FileSystem):
    """DCP's local file system whose written files are hashed as they are written (``digests``: name -> hex)."""

    def __init__(self):
        super().__init__()
        self.digests: dict[str, str] = {}
        self.lock = threading.Lock()  # DCP may write with several threads

    @contextmanager
    def create_stream(self, path, mode: str) -> Iterator[io.IOBase]:
        if "w" not in mode:
            with super().create_stream(path, mode) as stream:
                yield stream
            return
        with super().create_stream(path, mode) as raw:
            stream = HashingStream(raw)
            yield stream
            raw.flush()
        with self.lock:
            self.digests[Path(path).name] = stream.hash.hexdigest()

    def rename(self, path, new_path) -> None:
        super().rename(path, new_path)
        with self.lock:
            if Path(path).name in self.digests:
                self.digests[Path(new_path).name] = self.digests.pop(Path(path).name)


class DigestingWriter(FileSystemWriter):
    """``FileSystemWriter`` that records the XXH3-128 of every file this rank writes in ``RANK_FILE``."""

    def __init__(self, path: str | Path, rank: int, **kwargs):
        super().__init__(path, **kwargs)
        self.fs = DigestingFileSystem()
        self.writer_rank = rank

    def reset(self, checkpoint_id=None) -> None:
        super().reset(checkpoint_id)
        self.fs.digests.clear()

    def write_data(self, plan, planner):
        future = super().write_data(plan, planner)  # written by the time it returns (the future is done)
        self._record()
        return future

    def finish(self, metadata, results) -> None:
        super().finish(metadata, results)  # the coordinator's .metadata
        self._record()

    def _record(self) -> None:
        with self.fs.lock:
            text = json.dumps({"algorithm": ALGORITHM, "rank": self.writer_rank, "files": dict(self.fs.digests)})
        write_text_atomically(Path(self.path) / RANK_FILE.format(rank=self.writer_rank), text)


def write_rank_digests(directory: Path, rank: int, names: list[str]) -> None:
    """Hash files another writer made (DeepSpeed's own) and record them as this rank's, beside DCP's."""
    file = directory / RANK_FILE.format(rank=rank)
    recorded = json.loads(file.read_text())["files"] if file.is_file() else {}
    recorded.update({name: file_digest(directory / name) for name in names})
    write_text_atomically(file, json.dumps({"algorithm": ALGORITHM, "rank": rank, "files": recorded}))


def is_rank_file(path: Path) -> bool:
    return path.name.startswith("digests-rank_") and path.suffix == ".json"


def _rank_files(directory: Path) -> list[Path]:
    return sorted(p for p in directory.iterdir() if is_rank_file(p))


def recorded_digests(directory: Path) -> dict[str, tuple[str, int]]:
    """Every rank's recorded digests in ``directory``: {file: (hex, writing rank)}."""
    found = {}
    for file in _rank_files(directory):
        recorded = json.loads(file.read_text())
        if recorded["algorithm"] != ALGORITHM:
            raise ValueError(f"{file} records {recorded['algorithm']} digests, not {ALGORITHM}")
        found.update({name: (value, recorded["rank"]) for name, value in recorded["files"].items()})
    return found


def collect_rank_digests(directory: Path) -> tuple[dict[str, str], dict[str, int]]:
    """:func:`recorded_digests` as ({file: hex}, {file: rank}); the rank files are removed."""
    found = recorded_digests(directory)
    for file in _rank_files(directory):
        file.unlink()
    return {name: value for name, (value, _) in found.items()}, {name: rank for name, (_, rank) in found.items()}
