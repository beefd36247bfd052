"""The validation set as the paper defines it: a fixed set of clips plus the stratified holdout, split over ranks.

Two **parts**, both scored at every validation (train/validation.py):

- ``fixed``: ``data.val_clips`` clips of the ``data.validation`` sources (0: every clip), drawn once
  and deterministically, stratified by source: each source gets its share of N in proportion to its
  clip count (largest remainders, at least one clip each), and within a source the clips with the
  smallest ``stable_seed("validation", source, key)`` are taken. The same key always ranks the
  same, so the set does not depend on shard order, rank count or run.
- ``holdout``: every clip of the shards that ``data/subset.holdout_split`` keeps out of training
  (``data.holdout``), under its training source's name.

Every rank lists the same clips (tar headers only, no member data kept). A **group** is the clips of
one (part, source): its kind is the source's, so all ranks run the same kinds in the same order (the
SPMD rule). Rank r scores the contiguous slice ``[r m, (r + 1) m)`` of each group, m = ceil(n /
world size), padded to m with rows of weight 0, in batches of equal size on every rank; reading a
contiguous slice opens about 1/world of the group's shards. Batches are read from the shards at each
validation, so memory holds one batch, not the set.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

from awam_dist.data.shard_format import ShardUnreadable, iter_shard, read_groups
from awam_dist.data.specs import SourceSpec
from awam_dist.seeding import stable_seed

log = logging.getLogger(__name__)

FIXED, HOLDOUT = "fixed", "holdout"
PARTS = (FIXED, HOLDOUT)
HOLDOUT_SUFFIX = "/holdout"  # data/subset.holdout_split names the held-out shards of source S "S/holdout"


@dataclass(frozen=True)
class ValClip:
    """One validation clip: where it lies and which group it scores in."""

    part: str
    source: str
    kind: str
    path: str
    ordinal: int  # its group's position in the shard
    key: str
    index: int  # its position in the part (fixes its noise draws, whatever the rank count)


@dataclass(frozen=True)
class Group:
    part: str
    source: str
    kind: str
    clips: tuple[ValClip, ...]


def list_clips(spec: SourceSpec) -> list[tuple[str, int, str]]:
    """(shard, ordinal, key) of every sample group of a source, in sorted shard order; an unreadable shard is
    logged and left out (as training counts it)."""
    found = []
    for path in spec.expand():
        try:
            found += [(path, ordinal, key) for ordinal, key, _, _ in iter_shard(path, keep=lambda _: False)
                      if key is not None]
        except ShardUnreadable as exc:
            log.warning("validation: skipped unreadable shard %s", exc)
    return found


def stratified_counts(sizes: dict[str, int], total: int) -> dict[str, int]:
    """``total`` clips shared over sources in proportion to ``sizes`` (largest remainders), at least one each
    where a source has any, never more than it has; 0 = every clip."""
    if total <= 0 or total >= sum(sizes.values()):
        return dict(sizes)
    exact = {name: total * size / sum(sizes.values()) for name, size in sizes.items()}
    counts = {name: min(sizes[name], max(1 if sizes[name] else 0, math.floor(v))) for name, v in exact.items()}
    by_remainder = sorted(sizes, key=lambda n: (-(exact[n] - math.floor(exact[n])), n))
    while sum(counts.values()) < total:
        grown = False
        for name in by_remainder:
            if sum(counts.values()) < total and counts[name] < sizes[name]:
                counts[name] += 1
                grown = True
        if not grown:
            break
    return counts


def validation_groups(validation: Sequence, holdout: Sequence, clips: int = 0) -> list[Group]:
    """The groups of both parts: ``validation`` (``data.validation``) gives the fixed part of ``clips`` clips
    stratified by source, ``holdout`` (holdout_split's held-out specs) the holdout part, every clip."""
    groups = []
    specs = [SourceSpec.parse(s) for s in validation]
    listed = {spec.name: list_clips(spec) for spec in specs}
    counts = stratified_counts({name: len(found) for name, found in listed.items()}, clips)
    index = 0
    for spec in specs:
        ranked = sorted(listed[spec.name], key=lambda c: (stable_seed("validation", spec.name, c[2]), c))
        chosen = sorted(ranked[:counts[spec.name]])  # scored in shard order: each shard opened once per batch
        groups.append(Group(FIXED, spec.name, spec.kind, tuple(
            ValClip(FIXED, spec.name, spec.kind, path, ordinal, key, index + i)
            for i, (path, ordinal, key) in enumerate(chosen))))
        index += len(chosen)
    index = 0
    for spec in (SourceSpec.parse(s) for s in holdout):
        name = spec.name.removesuffix(HOLDOUT_SUFFIX)
        found = list_clips(spec)
        groups.append(Group(HOLDOUT, name, spec.kind, tuple(
            ValClip(HOLDOUT, name, spec.kind, path, ordinal, key, index + i)
            for i, (path, ordinal, key) in enumerate(found))))
        index += len(found)
    return [g for g in groups if g.clips]


def rank_batches(group: Group, rank: int, world_size: int, batch_size: int) -> list[list[ValClip | None]]:
    """Rank ``rank``'s batches of ``group``: its contiguous slice padded with None (weight-0 rows) to the same
    length on every rank, cut into batches of ``batch_size`` (the last shorter, equally on every rank)."""
    share = math.ceil(len(group.clips) / world_size)
    mine = list(group.clips[rank * share:(rank + 1) * share])
    mine += [None] * (share - len(mine))
    return [mine[i:i + batch_size] for i in range(0, share, batch_size)]


def read_members(clips: Sequence[ValClip]) -> Iterator[tuple[ValClip, dict | None, str | None]]:
    """(clip, its members, an error) for each clip, each shard read once, in the order given."""
    by_path: dict[str, set[int]] = {}
    for clip in clips:
        by_path.setdefault(clip.path, set()).add(clip.ordinal)
    read = {path: read_groups(path, ordinals) for path, ordinals in by_path.items()}
    for clip in clips:
        key, members, error = read[clip.path].get(clip.ordinal, (None, None, "not found in the shard"))
        if error is None and key != clip.key:
            error = f"expected sample {clip.key}, found {key} (the shard changed since the validation set was listed)"
        yield clip, members, error
