"""Run observability: ``metrics.jsonl`` (one JSON object per optimiser step), the rank-0 progress bar, W&B.

Only rank 0 writes. On resume, rows after the resumed step (and a torn last line) are
dropped first, atomically: they belong to steps that the restarted run repeats, so the file
always reads as one clean run.

Weights & Biases (``log.wandb``: offline by default, so nothing leaves the machine until
``wandb sync``; online when configured; disabled) gets the same numbers per step and the
preview PNGs. The W&B run id is kept in ``<run dir>/wandb_id``, so a resumed run continues
the same W&B run.
"""

from __future__ import annotations

import json
import math
import resource
import secrets
from pathlib import Path

import torch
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


def peak_memory_bytes(device: torch.device) -> int:
    """Peak memory of this process so far: allocated CUDA memory on a GPU, else the peak resident set size."""
    if device.type == "cuda":
        return int(torch.cuda.max_memory_allocated(device))
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024  # Linux reports KiB


def _start_wandb(run_dir: Path, mode: str, project: str, config: dict | None):
    import wandb

    id_file = run_dir / "wandb_id"
    run_id = id_file.read_text().strip() if id_file.exists() else secrets.token_hex(4)
    write_text_atomically(id_file, run_id + "\n")
    return wandb.init(project=project, id=run_id, resume="allow", mode=mode, dir=str(run_dir), config=config,
                      name=run_dir.name)


class MetricsWriter:
    def __init__(self, run_dir: Path, enabled: bool, start_step: int, total_steps: int, wandb: str = "disabled",
                 wandb_project: str = "affordance-wam", config: dict | None = None):
        self.enabled = enabled
        self.path = Path(run_dir) / "metrics.jsonl"
        self.bar = tqdm(total=total_steps, initial=start_step, disable=not enabled, desc="train", unit="step",
                        dynamic_ncols=True)
        if enabled and self.path.exists():
            kept = [line for line in self.path.read_text().splitlines() if _step_of(line) <= start_step]
            write_text_atomically(self.path, "".join(line + "\n" for line in kept))
        self.wandb = _start_wandb(Path(run_dir), wandb, wandb_project, config) if enabled and wandb != "disabled" \
            else None

    def write(self, row: dict) -> None:
        if not self.enabled:
            return
        with open(self.path, "a") as f:
            f.write(json.dumps({k: _clean(v) for k, v in row.items()}) + "\n")
        if self.wandb is not None:
            self._log_wandb(row)
        self.bar.update(1)
        self.bar.set_postfix(loss=f"{row['loss']:.4f}" if row.get("loss") is not None else "nan",
                             lr=f"{row['lr']:.2e}")

    def _log_wandb(self, row: dict) -> None:
        import wandb

        numbers = {k: v for k, v in row.items() if isinstance(v, (int, float)) and not isinstance(v, bool)
                   and k != "step" and math.isfinite(v)}
        for key, values in row.items():  # per-slot lists such as afd_peak_error_px
            if isinstance(values, list) and all(isinstance(v, (int, float)) for v in values):
                numbers.update({f"{key}/{i}": v for i, v in enumerate(values)})
        if "preview" in row:
            numbers["preview"] = wandb.Image(row["preview"])
        self.wandb.log(numbers, step=row["step"])

    def close(self) -> None:
        self.bar.close()
        if self.wandb is not None:
            self.wandb.finish()
