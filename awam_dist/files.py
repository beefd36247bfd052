"""Files: small ones written so that a crash leaves either the old content or the new, never a torn file, and
the content digests that catch a damaged one.

Checkpoints use XXH3-128 (fast; they are hashed at every save and resume, awam_dist/distributed/digests.py);
what leaves the training machine (exports, bundles) uses SHA-256, which ``sha256sum -c`` and model hubs speak.
"""

from __future__ import annotations

import hashlib
import mmap
import os
import tempfile
from pathlib import Path

import xxhash

_CHUNK = 1 << 24


def _digest_file(path: str | Path, digest) -> str:
    """Hash a file through a read-only memory map (no copy out of the page cache; 1.5x faster than reads here),
    or by reads where the file system cannot map it."""
    with open(path, "rb") as f:
        try:
            mapped = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        except (ValueError, OSError):  # an empty file, or a file system without mmap
            while block := f.read(_CHUNK):
                digest.update(block)
            return digest.hexdigest()
        with mapped:
            mapped.madvise(mmap.MADV_SEQUENTIAL)
            view = memoryview(mapped)
            try:
                for start in range(0, len(view), _CHUNK):
                    digest.update(view[start:start + _CHUNK])
            finally:
                view.release()
    return digest.hexdigest()


def xxh3_digest(path: str | Path) -> str:
    """The XXH3-128 of a file's content, as hex."""
    return _digest_file(path, xxhash.xxh3_128())


def sha256_digest(path: str | Path) -> str:
    """The SHA-256 of a file's content, as hex."""
    return _digest_file(path, hashlib.sha256())


def write_text_atomically(path: str | Path, text: str) -> None:
    """Write ``text`` to a temporary file beside ``path``, flush it to disk, then rename it over ``path``.

    The temporary name is unique per call, so concurrent writers of one path (parallel builder parts
    recording the same settings) each replace it whole instead of renaming each other's file away."""
    write_bytes_atomically(path, text.encode())


def write_bytes_atomically(path: str | Path, data: bytes) -> None:
    """:func:`write_text_atomically` for bytes."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        os.fchmod(fd, 0o644)  # mkstemp makes 0600; these are ordinary shared files
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
