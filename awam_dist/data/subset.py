"""The human-data scaling ablation's corpus: a fixed fraction of every human source (``data.human_subset``).

A subset is chosen by shard: each human source's shard files are ranked by a hash of their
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

from awam_dist.data.shards import SourceSpec
from awam_dist.seeding import stable_seed


def subset_shards(paths: Sequence[str], fraction: float) -> list[str]:
    """The kept shards of one source, in sorted order."""
    if not 0 < fraction <= 1:
        raise ValueError(f"the human subset fraction must lie in (0, 1], got {fraction}")
    ranked = sorted(paths, key=lambda p: (stable_seed("human_subset", os.path.basename(p)), p))
    keep = max(1, round(fraction * len(ranked)))
    return sorted(ranked[:keep])


def with_human_subset(sources: Sequence, fraction: float) -> list[SourceSpec]:
    """``sources`` as :class:`SourceSpec` entries, each human one reduced to its subset of shard files."""
    specs = [SourceSpec.parse(s) for s in sources]
    if fraction == 1:
        return specs
    return [SourceSpec(s.name, s.kind, tuple(glob.escape(p) for p in subset_shards(s.expand(), fraction)), s.weight)
            if s.kind == "human" else s for s in specs]
