"""Data set specs: a configured source's name, kind, shard patterns and weight, and the shards it names."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from awam_dist.data.schema import KINDS
from awam_dist.data.urls import expand as expand_pattern


class DataSourceError(RuntimeError):
    """A configured source cannot deliver: its pattern matches nothing, or none of its shards is readable."""


@dataclass(frozen=True)
class SourceSpec:
    """One data set: a name, the kind of its samples, shard patterns (globs and/or {a..b} ranges), a weight."""

    name: str
    kind: str
    shards: tuple[str, ...]
    weight: float = 1.0

    @classmethod
    def parse(cls, entry) -> SourceSpec:
        """From a mapping or an object with attributes ``name``, ``kind``, ``shards`` and optional ``weight``."""
        if isinstance(entry, SourceSpec):
            return entry
        get = (lambda k, d=None: entry.get(k, d)) if isinstance(entry, Mapping) else (
            lambda k, d=None: getattr(entry, k, d))
        name, kind, shards, weight = get("name"), get("kind"), get("shards"), get("weight", 1.0)
        if not name or not isinstance(name, str):
            raise ValueError(f"data source {entry!r} needs a 'name'")
        if kind not in KINDS:
            raise ValueError(f"data source '{name}': kind must be one of {KINDS}, got {kind!r}")
        if isinstance(shards, (str, Path)):
            shards = [shards]
        if not shards:
            raise ValueError(f"data source '{name}' needs 'shards' (a glob pattern or a list of them)")
        weight = float(weight)
        if not weight > 0:
            raise ValueError(f"data source '{name}': weight must be positive, got {weight}")
        return cls(name, kind, tuple(str(s) for s in shards), weight)

    def expand(self) -> list[str]:
        """The sorted shards (paths or URLs, see :mod:`awam_dist.data.urls`); :class:`DataSourceError` for a
        pattern that names none."""
        paths = set()
        for pattern in self.shards:
            matched = expand_pattern(pattern)
            if not matched:
                raise DataSourceError(f"data source '{self.name}': shard pattern {pattern} matches no file")
            paths.update(matched)
        return sorted(paths)


def fingerprint(paths: Sequence[str]) -> str:
    return hashlib.sha256("\n".join(os.path.basename(p) for p in paths).encode()).hexdigest()[:16]
