"""Where shards come from: local paths and globs, or URLs opened by webdataset's opener or fsspec.

A shard pattern is one of

- a local path or glob, with ``{a..b}`` ranges (``data/human/*.tar``, ``data/h-{000000..000099}.tar``);
- ``pipe:CMD``: the shard is the standard output of a shell command (``pipe:cat /data/h-000001.tar``,
  ``pipe:aws s3 cp s3://bucket/h-000001.tar -``), opened by webdataset's ``gopen``;
- ``http://`` / ``https://`` (webdataset's ``gopen``, which runs ``curl -f -s -L`` with retries);
- any other URL scheme (``s3://``, ``gs://``, ``az://``, ...) through fsspec when the scheme's
  implementation (s3fs, gcsfs, adlfs, ...) is installed; otherwise webdataset's own handler
  for it if it has one (``gs://`` through ``gsutil``), else an error that names the scheme.

URL patterns expand ``{a..b}`` ranges (webdataset's convention); only fsspec URLs may also glob
(``s3://bucket/human/*.tar``), since plain HTTP and commands cannot list. Whether a URL exists
is found out when it is read: a shard that does not open counts as unreadable there.
A shard is read once, front to back, so a stream that cannot seek is enough.
"""

from __future__ import annotations

import glob
import logging
import os
from urllib.parse import urlparse

import braceexpand
from webdataset.gopen import gopen

log = logging.getLogger(__name__)

GOPEN_SCHEMES = ("pipe", "http", "https", "file")  # always webdataset's opener


def scheme(pattern: str) -> str:
    """The URL scheme of a pattern ('' for a local path)."""
    return urlparse(pattern).scheme if "://" in pattern or pattern.startswith("pipe:") else ""


def uses_fsspec(url: str) -> bool:
    """Whether ``url`` is opened through fsspec: a scheme webdataset does not own, with fsspec's implementation
    of it installed."""
    name = scheme(url)
    if not name or name in GOPEN_SCHEMES:
        return False
    try:
        import fsspec

        fsspec.get_filesystem_class(name)
    except (ImportError, ValueError):  # fsspec itself, or the scheme's package, is missing
        return False
    return True


def expand(pattern: str) -> list[str]:
    """The shards one pattern names (sorted; possibly empty); see the module docstring."""
    names = []
    for part in braceexpand.braceexpand(pattern):
        if not scheme(part):
            names += [p for p in glob.glob(part, recursive=True) if os.path.isfile(p)]
        elif uses_fsspec(part) and glob.has_magic(part):
            import fsspec

            fs, path = fsspec.core.url_to_fs(part)
            names += [fs.unstrip_protocol(p) for p in fs.glob(path)]
        else:
            names.append(part)
    return sorted(set(names))


def open_shard(url: str):
    """A binary stream of the shard ``url`` (read it front to back; close it when done)."""
    if uses_fsspec(url):
        import fsspec

        return fsspec.open(url, "rb").open()
    return gopen(url, "rb")


def close_quietly(stream, url: str) -> None:
    """Close a shard's stream; a command that exits with an error at this point is logged, not raised."""
    try:
        stream.close()
    except Exception as exc:  # webdataset's Pipe raises OSError for a non-zero exit status
        log.warning("closing shard %s: %s", url, exc)
