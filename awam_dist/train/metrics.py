"""Run observability: ``metrics.jsonl`` (one JSON object per optimiser step), the rank-0 progress bar, W&B.

Only rank 0 writes. On resume, rows after the resumed step (and a torn last line) are
dropped first, atomically: they belong to steps that the restarted run repeats, so the file
always reads as one clean run.

Steps do not read the device: the trainer keeps each step's loss terms, gradient norm and skip
flag as device tensors and reads them with :func:`read_values` (one device-to-host copy) once per
``log.every`` steps; :class:`StepTimer` times steps with CUDA events on a GPU. :class:`HostReads`
counts the host reads of tensors inside a step (``AWAM_COUNT_HOST_READS=1``: the trainer then
writes ``host_reads`` per row), so a CPU test can show that a step makes none.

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
import time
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


def read_values(values: list) -> list:
    """Host values of ``values`` (tensors of any shape, or plain numbers, which pass through): every tensor
    comes back in one device-to-host copy, the one sync of a log read; a tensor becomes a list of floats."""
    tensors = [v for v in values if isinstance(v, torch.Tensor)]
    if not tensors:
        return list(values)
    devices = {t.device for t in tensors}
    flat = iter(torch.cat([t.detach().reshape(-1).to(tensors[0].device, torch.float64) for t in tensors]).tolist()
                if len(devices) == 1 else [x for t in tensors for x in t.detach().reshape(-1).double().tolist()])
    return [[next(flat) for _ in range(v.numel())] if isinstance(v, torch.Tensor) else v for v in values]


class StepTimer:
    """Wall time of one step: CUDA events on a GPU (recorded without a sync, resolved at the log read), the host
    clock elsewhere."""

    def __init__(self, device: torch.device):
        self.cuda = device.type == "cuda"
        if self.cuda:
            self.start, self.end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            self.start.record()
        else:
            self.start, self.end = time.perf_counter(), None

    def stop(self) -> None:
        if self.cuda:
            self.end.record()
        else:
            self.end = time.perf_counter()

    def seconds(self) -> float:
        if self.cuda:
            self.end.synchronize()  # at the log read: the step's values are already on the host
            return self.start.elapsed_time(self.end) / 1000
        return self.end - self.start


def event_seconds(events: list) -> float:
    """Summed seconds of (start, end) CUDA event pairs (at a log read)."""
    for _, end in events:
        end.synchronize()
    return sum(start.elapsed_time(end) for start, end in events) / 1000


class HostReads:
    """Counts tensor reads by the host (``item``, ``tolist``, ``bool``/``float``/``int`` of a tensor, ``numpy``) while
    active: each is a device sync on a GPU. ``count`` accumulates over uses. It wraps those Tensor methods (not a
    TorchFunctionMode, which compiled blocks would have to trace)."""

    READS = ("item", "tolist", "__bool__", "__float__", "__int__", "__index__", "numpy")

    def __init__(self):
        self.count, self.saved = 0, {}

    def _counting(self, method):
        def read(tensor, *args, **kwargs):
            self.count += 1
            return method(tensor, *args, **kwargs)
        return read

    def __enter__(self) -> HostReads:
        self.saved = {name: getattr(torch.Tensor, name) for name in self.READS}
        for name, method in self.saved.items():
            setattr(torch.Tensor, name, self._counting(method))
        return self

    def __exit__(self, *exc) -> None:
        for name, method in self.saved.items():
            setattr(torch.Tensor, name, method)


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
