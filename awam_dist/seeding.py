"""Counter-based seeds: a 63-bit integer from any sequence of parts, the same on every rank and run.

Everything random in a run (initialisation per module, every sample, every flow draw,
shard order and mixing) is seeded this way from ``run.seed`` and the thing's own
coordinates, so no random state has to be carried from one step to the next.
"""

from __future__ import annotations

import hashlib


def stable_seed(*parts) -> int:
    return int.from_bytes(hashlib.sha256("/".join(map(str, parts)).encode()).digest()[:8], "little") >> 1
