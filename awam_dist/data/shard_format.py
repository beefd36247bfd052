"""The shard format: writing samples into webdataset tar shards and reading a shard's sample groups back.

**Format.** Samples follow :mod:`awam_dist.data.schema`; a shard is a plain (uncompressed)
tar in webdataset's layout, ``<key>.<member>`` with a sample's members next to each other.
:class:`ShardWriter` writes through webdataset's ``TarWriter`` with encoding off: this module
encodes arrays itself with ``np.save(..., allow_pickle=False)`` and dicts as JSON. A shard is
a local path or a URL (``pipe:``, ``http(s)://``, ``s3://``/``gs://`` through fsspec; see
:mod:`awam_dist.data.urls`), opened by webdataset's ``gopen`` or fsspec and read once, front
to back, as a stream by :mod:`tarfile` (with webdataset's key/suffix split) rather than
webdataset's pipeline: its error handlers get an exception, not the key and shard of the
sample to skip, it takes a tar cut at a member boundary for a complete one, and its default
decoders unpickle ``.pyd``/``.pickle`` members. Here the only decoders are numpy without
pickle and json (:func:`schema.validate`), a shard without its end-of-archive marker counts
as truncated, and a member's data is kept only by the reader that owns its sample.
"""

from __future__ import annotations

import io
import json
import os
import tarfile
from collections import deque
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path

import numpy as np
import torch
from webdataset import TarWriter
from webdataset.tariterators import base_plus_ext

from awam_dist.data.urls import close_quietly, open_shard


class ShardUnreadable(RuntimeError):
    """A shard that cannot be opened as a tar archive at all."""

    def __init__(self, path: str, reason: str):
        self.path, self.reason = path, reason
        super().__init__(f"shard {path} cannot be read: {reason}")

    def __reduce__(self):
        return type(self), (self.path, self.reason)


def encode_sample(sample: Mapping) -> dict[str, bytes]:
    """Tar members of one sample: arrays -> ``.npy`` (no pickle), dicts -> ``.json``, bytes kept as given.

    A name without extension gets one from its value (``rgb`` -> ``rgb.npy``, ``meta`` -> ``meta.json``);
    bytes need a named extension (that is how tests write deliberately broken members)."""
    members = {}
    for name, value in sample.items():
        if isinstance(value, (bytes, bytearray, memoryview)):
            if "." not in name:
                raise ValueError(f"raw member '{name}' needs an extension in its name")
            members[name] = bytes(value)
        elif isinstance(value, (np.ndarray, torch.Tensor)):
            if isinstance(value, torch.Tensor):
                value = value.detach().cpu().numpy()
            buffer = io.BytesIO()
            np.save(buffer, value, allow_pickle=False)
            members[name if name.endswith(".npy") else f"{name}.npy"] = buffer.getvalue()
        elif isinstance(value, Mapping):
            members[name if name.endswith(".json") else f"{name}.json"] = json.dumps(dict(value)).encode("utf-8")
        else:
            raise TypeError(f"member '{name}': cannot encode {type(value).__name__} (arrays, dicts or bytes)")
    return members


class ShardWriter:
    """Writes samples into tar shards of at most ``max_samples`` each, named ``pattern % index``.

    ``pattern`` is e.g. ``"out/robot-%06d.tar"``. Each shard is written under ``<name>.tmp`` and
    renamed when it is full or the writer closes, so a glob for ``*.tar`` never matches a
    half-written shard. Keys must be unique within the writer and contain no '.' (webdataset
    splits a member name at the first dot of its file name).
    """

    def __init__(self, pattern: str | Path, max_samples: int = 1000, start_index: int = 0):
        pattern = str(pattern)
        if max_samples < 1:
            raise ValueError("max_samples must be at least 1")
        try:
            pattern % start_index
        except TypeError:
            raise ValueError(f"shard pattern {pattern!r} needs one integer placeholder such as %06d") from None
        self.pattern, self.max_samples, self.index = pattern, max_samples, start_index
        self.paths: list[str] = []
        self._keys: set[str] = set()
        self._file, self._tar, self._count = None, None, 0

    def write(self, key: str, sample: Mapping) -> str:
        """Add one sample (see :func:`encode_sample`); returns the shard it went into."""
        if not key or "." in key or key.startswith("_"):
            raise ValueError(f"sample key {key!r} must be non-empty, without '.', and not start with '_'")
        if key in self._keys:
            raise ValueError(f"sample key {key!r} was written before")
        members = encode_sample(sample)
        if self._tar is None:
            self._open()
        self._tar.write({"__key__": key, **members})
        self._keys.add(key)
        self._count += 1
        path = self.pattern % self.index
        if self._count >= self.max_samples:
            self._finish()
        return path

    def _open(self) -> None:
        path = self.pattern % self.index
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self._file = open(f"{path}.tmp", "wb")
        self._tar = TarWriter(self._file, encoder=False, mtime=0)  # mtime 0: identical input gives identical shards
        self._count = 0

    def _finish(self) -> None:
        path = self.pattern % self.index
        self._tar.close()
        self._file.close()
        os.replace(f"{path}.tmp", path)
        self.paths.append(path)
        self._file, self._tar = None, None
        self.index += 1

    def close(self) -> list[str]:
        """Finish the open shard; returns every shard written."""
        if self._tar is not None:
            self._finish()
        return list(self.paths)

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _Tail:
    """A stream read through, counting its bytes and keeping the last ``KEEP`` of them (to check a tar's end)."""

    KEEP = 64 * 1024

    def __init__(self, stream):
        self.stream, self.count, self.kept, self.chunks = stream, 0, 0, deque()

    def read(self, size: int = -1) -> bytes:
        data = self.stream.read(size)
        if data:
            self.count += len(data)
            self.chunks.append(data)
            self.kept += len(data)
            while self.kept - len(self.chunks[0]) >= self.KEEP:
                self.kept -= len(self.chunks.popleft())
        return data

    def has_end_marker(self, offset: int) -> bool:
        """Whether the two zero blocks of a tar end-of-archive marker start at ``offset`` (reading on to them)."""
        while self.count < offset + 2 * tarfile.BLOCKSIZE and self.read(offset + 2 * tarfile.BLOCKSIZE - self.count):
            pass
        data = b"".join(self.chunks)
        first = self.count - len(data)
        if offset < first:
            raise RuntimeError(f"tar offset {offset} lies before the kept tail ({first}..{self.count})")
        tail = data[offset - first: offset - first + 2 * tarfile.BLOCKSIZE]
        return len(tail) == 2 * tarfile.BLOCKSIZE and not tail.strip(b"\0")


def iter_shard(path: str, start: int = 0,
               keep: Callable[[int], bool] | None = None) -> Iterator[tuple[int, str | None, dict | None, str | None]]:
    """The sample groups of one shard in order, as ``(ordinal, key, members, error)``, from ordinal ``start`` on.

    ``path`` is a local path or a URL (:mod:`awam_dist.data.urls`); the shard is read once, front to
    back, as a stream. ``members`` maps a member suffix (``rgb.npy``) to its bytes; it is None, and no
    data is kept, for a group that ``keep(ordinal)`` rejects. ``error`` is set for a group the shard's
    truncation or corruption cut off or made doubtful (the last group before the damage). Raises
    :class:`ShardUnreadable` (on the first ``next``) when the shard does not open as a tar archive.
    """
    try:
        stream = open_shard(path)
    except Exception as exc:  # OSError, ValueError (no handler for the scheme), fsspec's own errors
        raise ShardUnreadable(path, f"{type(exc).__name__}: {exc}") from None
    try:
        f = _Tail(stream)
        try:
            tar = tarfile.open(fileobj=f, mode="r|")
        except (tarfile.TarError, OSError, EOFError) as exc:
            raise ShardUnreadable(path, f"not a tar archive ({exc})") from None
        ordinal, key, members, error, take = -1, None, None, None, False
        damage = None
        try:
            for info in tar:
                if not info.isreg():
                    continue
                prefix, suffix = base_plus_ext(info.name)
                if prefix is None:
                    continue
                if prefix != key:
                    if key is not None and ordinal >= start:
                        yield ordinal, key, members if take else None, error if take else None
                    ordinal += 1
                    key, members, error = prefix, {}, None
                    take = ordinal >= start and (keep is None or keep(ordinal))
                if take:
                    suffix = suffix.lower()
                    if suffix in members:
                        error = f"member '{suffix}' appears twice"
                    else:
                        members[suffix] = tar.extractfile(info).read()
            if not f.has_end_marker(tar.offset):
                damage = "the shard ends without a tar end-of-archive marker (truncated)"
        except (tarfile.TarError, OSError, EOFError) as exc:
            damage = f"the shard is truncated or corrupt here ({type(exc).__name__}: {exc})"
        if key is None:  # not one sample: the damage is reported against ordinal 0
            if damage is not None and start == 0 and (keep is None or keep(0)):
                yield 0, "(start of shard)", None, damage
            return
        if ordinal >= start:
            if damage is not None:
                error = damage
            yield ordinal, key, members if take else None, error if take else None
    finally:
        close_quietly(stream, path)


def read_groups(path: str, ordinals: set[int]) -> dict[int, tuple[str | None, dict | None, str | None]]:
    """Re-read the groups at ``ordinals`` of one shard (to restore a shuffle buffer)."""
    found = {}
    if not ordinals:
        return found
    last = max(ordinals)
    try:
        for ordinal, key, members, error in iter_shard(path, min(ordinals), lambda o: o in ordinals):
            if ordinal in ordinals:
                found[ordinal] = (key, members, error)
            if ordinal >= last:
                break
    except ShardUnreadable as exc:
        reason = str(exc)
        return {o: (None, None, reason) for o in ordinals}
    return found
