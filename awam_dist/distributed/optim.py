"""AdamW over the trainable parameters and the learning-rate schedule (warmup, then constant or cosine).

Parameter groups: no weight decay for norms, biases, adaLN tables and learned embeddings
(every parameter with fewer than two dimensions, and the per-stream embeddings), decay for
every weight matrix and convolution kernel. The implementation is fused (CUDA and CPU) unless
``optim.implementation`` says otherwise; the FSDP2 engine then runs it over the local shards with the
skip decided on the device (:func:`fused_step_local`).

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


def implementation_flags(cfg: OptimConfig) -> dict[str, bool]:
    """AdamW's ``fused``/``foreach`` arguments for ``optim.implementation`` (auto: fused, which torch has for CUDA
    and the CPU, and which lets the engine skip a step without reading it on the host)."""
    impl = cfg.implementation
    if impl == "auto":
        impl = "fused"
    return {"fused": {"fused": True}, "foreach": {"foreach": True}, "for_loop": {"foreach": False}}[impl]


def local_shard(t: torch.Tensor) -> torch.Tensor:
    """A DTensor's local shard (a plain tensor as it is)."""
    return t.to_local() if hasattr(t, "to_local") else t


@torch.no_grad()
def fused_step_local(optimizer: torch.optim.AdamW, found_inf: torch.Tensor) -> None:
    """One fused AdamW step over the local shards, applied or not as ``found_inf`` (a 0-dim float tensor on the
    device, 0 or 1) says, without the host reading it.

    The same kernel and arguments as ``torch.optim.AdamW(fused=True).step()`` with a GradScaler's
    ``found_inf`` (torch's ``_fused_adam``: step counts +1, ``torch._fused_adamw_``, step counts -found_inf):
    an applied step is exactly torch's; a skipped one leaves parameters, moments and step counts as they
    were (the kernel returns early), as if AdamW had not run. The tensors are the DTensors' local shards, so
    there is no DTensor dispatch per op (1,688 parameters at awam_5b). Parameters without a gradient are
    left out, as AdamW leaves them. Needs an optimiser built with ``fused=True`` (its step counts live on
    the device) and no amsgrad/maximize.
    """
    for group in optimizer.param_groups:
        if not group["fused"] or group["amsgrad"] or group["maximize"]:
            raise ValueError("fused_step_local needs AdamW(fused=True) without amsgrad or maximize")
        params, grads, exp_avgs, exp_avg_sqs, steps = [], [], [], [], []
        for p in group["params"]:
            if p.grad is None:
                continue
            state = optimizer.state[p]
            if not state:  # AdamW's lazy state (the engine creates it up front: initialise_state)
                initialise_state(optimizer)
            params.append(local_shard(p))
            grads.append(local_shard(p.grad))
            exp_avgs.append(local_shard(state["exp_avg"]))
            exp_avg_sqs.append(local_shard(state["exp_avg_sq"]))
            steps.append(state["step"])
        if not params:
            continue
        beta1, beta2 = group["betas"]
        grouped = torch.optim.Optimizer._group_tensors_by_device_and_dtype([params, grads, exp_avgs, exp_avg_sqs,
                                                                             steps])
        for (device, _), ((d_params, d_grads, d_avgs, d_sqs, d_steps), _) in grouped.items():
            inf = found_inf.to(device, non_blocking=True)
            torch._foreach_add_(d_steps, 1)
            torch._fused_adamw_(d_params, d_grads, d_avgs, d_sqs, [], d_steps, amsgrad=False, lr=group["lr"],
                                beta1=beta1, beta2=beta2, weight_decay=group["weight_decay"], eps=group["eps"],
                                maximize=False, grad_scale=None, found_inf=inf)
            torch._foreach_sub_(d_steps, [inf] * len(d_steps))


def build_optimizer(model: nn.Module, cfg: OptimConfig) -> torch.optim.AdamW:
    groups = parameter_groups(model, cfg.weight_decay)
    if not groups:
        raise ValueError("the model has no trainable parameters")
    optimizer = torch.optim.AdamW(groups, lr=cfg.lr, betas=tuple(cfg.betas), eps=cfg.eps,
                                  **implementation_flags(cfg))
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
