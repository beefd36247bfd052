"""Run observability: ``metrics.jsonl`` (one JSON object per optimiser step) and the rank-0 progress bar.

Only rank 0 writes. On resume, rows after the resumed step (and a torn last line) are
dropped first, atomically: they belong to steps that the restarted run repeats, so the file
always reads as one clean run.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from tqdm import tqdm

from awam_dist.files import write_text_atomically


def _clean(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None if math.isnan(value) else ("inf" if value > 0 else "-inf")
    return value


def _step_of(line: str) -> float:
    """The step of a metrics line; a torn line (a rank killed mid-write) counts as after every step."""
    try:
        return json.loads(line)["step"]
    except (ValueError, KeyError, TypeError):
        return math.inf


class MetricsWriter:
    def __init__(self, run_dir: Path, enabled: bool, start_step: int, total_steps: int):
        self.enabled = enabled
        self.path = Path(run_dir) / "metrics.jsonl"
        self.bar = tqdm(total=total_steps, initial=start_step, disable=not enabled, desc="train", unit="step",
                        dynamic_ncols=True)
        if enabled and self.path.exists():
            kept = [line for line in self.path.read_text().splitlines() if _step_of(line) <= start_step]
            write_text_atomically(self.path, "".join(line + "\n" for line in kept))

    def write(self, row: dict) -> None:
        if not self.enabled:
            return
        with open(self.path, "a") as f:
            f.write(json.dumps({k: _clean(v) for k, v in row.items()}) + "\n")
        self.bar.update(1)
        self.bar.set_postfix(loss=f"{row['loss']:.4f}" if row.get("loss") is not None else "nan",
                             lr=f"{row['lr']:.2e}")

    def close(self) -> None:
        self.bar.close()
