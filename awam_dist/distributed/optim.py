"""AdamW over the trainable parameters and the learning-rate schedule (warmup, then constant or cosine).

Parameter groups: no weight decay for norms, biases, adaLN tables and learned embeddings
(every parameter with fewer than two dimensions, and the per-stream embeddings), decay for
every weight matrix and convolution kernel. The implementation is fused on CUDA and foreach
elsewhere unless ``optim.implementation`` says otherwise; both work on FSDP2's DTensor shards.

Optimiser state exists for every trainable parameter from the start (:func:`initialise_state`),
exactly as AdamW would create it lazily at the parameter's first gradient: step 0, zero
moments. AdamW skips a parameter without a gradient, so nothing changes until then, but a
checkpoint written before some parameters trained (codec calibration, World-only warmup)
holds their state, and loading it needs no invented state (DCP's loader would otherwise run
a zero-gradient step that sets every step count to 1 and breaks the bias correction).
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.optim.optimizer import _get_scalar_dtype

from awam_dist.config import OptimConfig

NO_DECAY_NAMES = ("_embedding",)  # learned per-stream embeddings (world.afd_embedding, world.heat_embedding)


def decays(name: str, param: torch.Tensor) -> bool:
    if param.ndim < 2 or name.endswith(NO_DECAY_NAMES):
        return False
    return "modulation" not in name


def parameter_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """Trainable parameters split into decayed and not-decayed groups (frozen ones are left out)."""
    decay, no_decay = [], []
    for name, param in model.named_parameters():
        if param.requires_grad:
            (decay if decays(name, param) else no_decay).append(param)
    return [g for g in ({"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0})
            if g["params"]]


def implementation_flags(cfg: OptimConfig, device: torch.device) -> dict[str, bool]:
    """AdamW's ``fused``/``foreach`` arguments for ``optim.implementation`` on ``device``."""
    impl = cfg.implementation
    if impl == "auto":
        impl = "fused" if device.type == "cuda" else "foreach"
    return {"fused": {"fused": True}, "foreach": {"foreach": True}, "for_loop": {"foreach": False}}[impl]


def build_optimizer(model: nn.Module, cfg: OptimConfig, device: torch.device) -> torch.optim.AdamW:
    groups = parameter_groups(model, cfg.weight_decay)
    if not groups:
        raise ValueError("the model has no trainable parameters")
    optimizer = torch.optim.AdamW(groups, lr=cfg.lr, betas=tuple(cfg.betas), eps=cfg.eps,
                                  **implementation_flags(cfg, device))
    initialise_state(optimizer)
    return optimizer


@torch.no_grad()
def initialise_state(optimizer: torch.optim.AdamW) -> None:
    """Give every parameter without state the state AdamW creates at its first gradient (torch's
    ``Adam._init_group``): ``step`` 0 (on the parameter's device when fused or capturable, else a CPU
    scalar) and zero ``exp_avg``/``exp_avg_sq`` (``max_exp_avg_sq`` with amsgrad) shaped like the
    parameter (DTensor shards stay shards)."""
    for group in optimizer.param_groups:
        on_device = group["fused"] or group["capturable"]
        for p in group["params"]:
            state = optimizer.state[p]
            if state:
                continue
            step_dtype = _get_scalar_dtype(is_fused=group["fused"])
            state["step"] = (torch.zeros((), dtype=step_dtype, device=p.device) if on_device
                             else torch.tensor(0.0, dtype=step_dtype))
            moments = ("exp_avg", "exp_avg_sq", "max_exp_avg_sq") if group["amsgrad"] else ("exp_avg", "exp_avg_sq")
            for name in moments:
                state[name] = torch.zeros_like(p, memory_format=torch.preserve_format)


def lr_factor(step: int, cfg: OptimConfig, total_steps: int) -> float:
    """Multiplier of optim.lr for optimiser step ``step`` (0-based): linear warmup, then constant or cosine."""
    if step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    if cfg.schedule == "constant":
        return 1.0
    span = max(total_steps - cfg.warmup_steps, 1)
    progress = min((step - cfg.warmup_steps) / span, 1.0)
    return cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


def build_schedule(optimizer: torch.optim.Optimizer, cfg: OptimConfig, total_steps: int):
    """LambdaLR over :func:`lr_factor`; its state (the step count) goes into the checkpoint."""
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: lr_factor(step, cfg, total_steps))
