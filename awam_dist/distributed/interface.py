"""What the trainer needs from a training backend: the ``Engine`` protocol, its step report, and freezing.

Both backends implement it (FSDP2 in engine.py, DeepSpeed ZeRO-3 in deepspeed.py); engine.py's
``build_engine`` picks one. engine.py's docstring describes the calls.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import torch

from awam_dist.config import ConfigError
from awam_dist.model.awam import AffordanceWAM


@dataclass
class StepReport:
    grad_norm: float | torch.Tensor  # global L2 norm before clipping (nan/inf when the step was skipped for it)
    skipped: bool | torch.Tensor  # a 0-dim device tensor when decided on the device (not read here)
    lr: float  # the learning rate this step used


class Engine(Protocol):
    """What the trainer needs from a backend: FSDP2Engine below, DeepSpeedEngine in deepspeed.py."""

    model: torch.nn.Module  # called as model(batch, **loss_kwargs) -> dict of loss terms
    module: AffordanceWAM  # the model itself, for shapes and calls other than the loss
    native_save: Callable[[Path], None] | None  # a backend's own checkpoint files, beside the DCP entries
    native_load: Callable[[Path], None] | None

    def load_model_weights(self, path: str) -> None: ...

    def micro_step(self, batch: dict, scale: float, pending: frozenset[str] = frozenset(),
                   runs: frozenset[str] = frozenset({"world", "action", "codec"}),
                   **loss_kwargs) -> dict[str, torch.Tensor]: ...

    def optimizer_step(self, skip: bool | torch.Tensor = False) -> StepReport: ...

    def checkpoint_states(self, trainable_only: bool = False) -> dict: ...


def freeze(model: torch.nn.Module, prefixes: list[str]) -> None:
    """Turn off gradients for every parameter under the given module names (Stage II: 'world', 'codec')."""
    names = dict(model.named_modules())
    for prefix in prefixes:
        if prefix not in names:
            raise ConfigError(f"train.freeze names '{prefix}', which is not a module of the model; "
                              f"top-level modules: {', '.join(n for n, _ in model.named_children())}")
        for p in names[prefix].parameters():
            p.requires_grad_(False)
