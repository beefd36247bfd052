"""Fixed, hash-chosen parts of the training sources: the stratified validation holdout (``data.holdout``) and
the human-data scaling ablation's corpus (``data.human_subset``).

**Holdout**: of every training source (human and robot alike, so the validation set is
stratified by source), the shards ranked first by a hash of their file name, a fraction
``data.holdout`` of them and at least one, are set aside: training never opens them, and the
validation losses and checkpoint selection read them beside ``data.validation``, as sources
named ``<name>/holdout``. A source needs at least two shards to give one away.

**Human subset**:
a subset is chosen by shard: each human source's shard files are ranked by a hash of their
file name alone and the first ``round(fraction x count)`` (at least one) are kept. So the
subset is the same for every rank, worker, seed and resume, the rows are nested (the 20%
subset lies inside the 40% one, and so on), and shards left out are never opened. The
granularity is one shard; a corpus of equal-sized shards gets the fraction of its clips to
within one shard. Robot sources are never reduced: the ablation keeps robot exposure and the
update count fixed and changes only how much distinct human video the World sees (the
human micro-batches then repeat the subset more often).
"""

from __future__ import annotations

import glob
import os
from collections.abc import Sequence

from awam_dist.data.specs import SourceSpec
from awam_dist.seeding import stable_seed


def subset_shards(paths: Sequence[str], fraction: float) -> list[str]:
    """The kept shards of one source, in sorted order."""
    if not 0 < fraction <= 1:
        raise ValueError(f"the human subset fraction must lie in (0, 1], got {fraction}")
    ranked = sorted(paths, key=lambda p: (stable_seed("human_subset", os.path.basename(p)), p))
    keep = max(1, round(fraction * len(ranked)))
    return sorted(ranked[:keep])


def holdout_split(sources: Sequence, fraction: float) -> tuple[list[SourceSpec], list[SourceSpec]]:
    """(the training sources without their held-out shards, the held-out shards as sources ``<name>/holdout``)."""
    specs = [SourceSpec.parse(s) for s in sources]
    if fraction == 0:
        return specs, []
    if not 0 < fraction < 1:
        raise ValueError(f"data.holdout must lie in [0, 1), got {fraction}")
    train, held = [], []
    for spec in specs:
        paths = spec.expand()
        if len(paths) < 2:
            raise ValueError(f"data.holdout: source '{spec.name}' has {len(paths)} shard; holding out needs at least 2 "
                             f"(write more, smaller shards, or set data.holdout=0 and give data.validation)")
        ranked = sorted(paths, key=lambda p: (stable_seed("holdout", os.path.basename(p)), p))
        count = min(max(1, round(fraction * len(ranked))), len(ranked) - 1)
        escape = lambda names: tuple(glob.escape(p) for p in sorted(names))  # noqa: E731
        train.append(SourceSpec(spec.name, spec.kind, escape(ranked[count:]), spec.weight))
        held.append(SourceSpec(f"{spec.name}/holdout", spec.kind, escape(ranked[:count]), spec.weight))
    return train, held


def with_human_subset(sources: Sequence, fraction: float) -> list[SourceSpec]:
    """``sources`` as :class:`SourceSpec` entries, each human one reduced to its subset of shard files."""
    specs = [SourceSpec.parse(s) for s in sources]
    if fraction == 1:
        return specs
    return [SourceSpec(s.name, s.kind, tuple(glob.escape(p) for p in subset_shards(s.expand(), fraction)), s.weight)
            if s.kind == "human" else s for s in specs]
