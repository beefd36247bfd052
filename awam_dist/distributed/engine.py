"""The FSDP2 backend behind the trainer interface (DeepSpeed's twin lives in deepspeed.py), and the choice of backend.

The trainer talks to an engine (the ``Engine`` protocol, interface.py) through these calls:

- ``micro_step(batch, scale, pending, runs, **loss_kwargs)``: forward (the model's loss) and
  backward of one micro-batch; ``pending`` names the parts of the model ('world', 'action',
  'codec') that run again in a later micro-batch of the same step, ``runs`` those this one trains;
- ``optimizer_step(skip)``: global gradient norm across shards, clipping, AdamW and the LR
  schedule, or, when the loss or the norm is not finite (or ``skip``), no update at all. ``skip``
  may be a device tensor: with the fused optimiser (the default) the decision stays on the device
  (the norm, the clip coefficient and the skip are tensors; :func:`optim.fused_step_local` applies
  the update or not), so the step never waits for the GPU; the report holds device tensors that
  the trainer reads once per ``log.every`` steps;
- ``checkpoint_states()`` / ``native_save`` / ``native_load``: what the checkpoint holds;
- ``module``: the AffordanceWAM (for shapes and inference-style calls).

The model is built on the meta device, parallelised (parallelize.py), then materialised
shard by shard; no rank ever holds a full copy. A fresh run from Wan2.2 weights allocates the
World's shards without initialising them and each rank reads only its own rows of every
tensor from the safetensors files (model/weights.py's StoredTensor).

Gradient reduction over micro-batches: by default every micro-batch reduce-scatters its
gradients, so accumulated gradients stay sharded (deferring the reduce-scatter makes FSDP2
hold unsharded fp32 World gradients between micro-batches, 18.6 GiB per GPU for awam_5b,
see tools/memory_plan.py).
Under HSDP the cross-replica all-reduce is deferred to the last micro-batch in which a unit
runs. ``dist.defer_reduce_scatter`` also defers the reduce-scatter (no extra communication,
for models whose unsharded gradients fit). A unit reduces in the last micro-batch that uses
it, which matters for the Action Expert when the step's last micro-batch is a human one.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch
import torch.distributed.checkpoint as dcp
from safetensors import safe_open

from awam_dist.config import Config, ConfigError
from awam_dist.distributed.checkpoint import ModelState, OptimizerState, model_checkpoint, verified_init
from awam_dist.distributed.env import DistEnv
from awam_dist.distributed.interface import Engine, StepReport, freeze
from awam_dist.distributed.parallelize import (DTYPES, copy_into_shard, fsdp_groups, fsdp_units, load_pretrained,
                                               materialise, parallelize)
from awam_dist.distributed.optim import build_optimizer, build_schedule, fused_step_local, local_shard
from awam_dist.model.awam import AffordanceWAM
from awam_dist.model.weights import backbone_names

log = logging.getLogger(__name__)


def global_grad_norm(params: list[torch.Tensor], device: torch.device | None = None) -> torch.Tensor:
    """L2 norm of all gradients across every shard and rank (a plain scalar tensor, on ``device`` without gradients)."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.zeros((), device=device)
    norm = torch.nn.utils.get_total_norm(grads, norm_type=2.0, foreach=True)
    return norm.full_tensor() if hasattr(norm, "full_tensor") else norm


class FSDP2Engine:
    native_save = None  # everything lives in DCP
    native_load = None

    def __init__(self, cfg: Config, env: DistEnv, initialise: bool = True, pretrained: str | None = None):
        """``initialise=False`` (a resumed run) allocates the shards without computing initial values;
        ``pretrained`` (``run.wan_weights`` of a fresh run) fills the World from Wan2.2 weights instead of
        initialising it, each rank reading only its own rows."""
        self.cfg, self.env = cfg, env
        with torch.device("meta"):
            model = AffordanceWAM(cfg.model)
        freeze(model, cfg.train.freeze)
        frozen_dtype = DTYPES[cfg.dist.frozen_dtype]
        for p in model.parameters():  # before sharding: FSDP2 keeps each shard in its parameter's dtype
            if not p.requires_grad:
                p.data = p.data.to(frozen_dtype)
        parallelize(model, env, cfg.dist)
        if initialise:
            materialise(model, env.device, cfg.run.seed, skip=backbone_names(model) if pretrained else set())
            if pretrained:
                self.load_report = load_pretrained(model, pretrained)
        else:
            model.to_empty(device=env.device)
        self.units = fsdp_units(model)
        kept = {id(m) for group in fsdp_groups(model, cfg.dist) if not group.reshard_after_forward
                for m in group.modules}  # the rule apply_fsdp sharded them by; the root follows the global flag
        self.kept_gathered = [unit for unit, _ in self.units
                              if id(unit) in kept or (unit is model and not cfg.dist.reshard_after_forward)]
        for unit, _ in self.units:
            # Gather each unit once now: FSDP2 fails in a backward that first meets a unit which has never been
            # gathered (the Action Expert when a resumed run starts with a human micro-batch).
            unit.unshard()
            unit.reshard()
        self.model = self.module = model
        self.params = [p for p in model.parameters() if p.requires_grad]
        self.optimizer = build_optimizer(model, cfg.optim)
        self.device_skip = all(g["fused"] for g in self.optimizer.param_groups)  # optim.fused_step_local
        self.schedule = build_schedule(self.optimizer, cfg.optim, cfg.train.steps)

    def load_model_weights(self, path: str | Path) -> None:
        """Every model parameter from a checkpoint, a run directory or an exported .safetensors (``run.init_from``).

        A run directory means its newest complete checkpoint. The optimiser and schedules stay
        fresh. DCP reshards a checkpoint of any world size (one that stores only its trainable
        parameters gets the rest from its own init first); a safetensors file (tools/export.py)
        is read one tensor at a time into this rank's shards.
        """
        source = Path(path)
        if source.suffix != ".safetensors":
            try:
                source = model_checkpoint(source, verify=False)  # the trainer's ranks verified it together
                base = verified_init(source)
            except (ValueError, FileNotFoundError) as exc:
                raise ConfigError(f"run.init_from: {exc}") from None
            if base is not None:
                self.load_model_weights(base)
            dcp.load({"model": ModelState(self.model, trainable_only=base is not None)}, checkpoint_id=str(source))
        elif source.is_file():
            params = {**dict(self.model.named_parameters()), **dict(self.model.named_buffers())}
            with safe_open(str(source), framework="pt") as f:
                keys = set(f.keys())
                if keys != params.keys():
                    missing, extra = sorted(params.keys() - keys), sorted(keys - params.keys())
                    raise ConfigError(f"run.init_from {source} does not hold this model's parameters "
                                      f"(missing {missing[:5]}, unexpected {extra[:5]})")
                for name, param in params.items():
                    copy_into_shard(param, f.get_tensor(name))
        else:
            raise ConfigError(f"run.init_from {source} does not exist")
        log.info("model weights from %s (optimiser fresh)", source)

    def micro_step(self, batch: dict, scale: float, pending: frozenset[str] = frozenset(),
                   runs: frozenset[str] = frozenset({"world", "action", "codec"}),
                   **loss_kwargs) -> dict[str, torch.Tensor]:
        # ``runs`` (the parts this micro-batch trains) is not needed here: a part that did not run has no gradient
        for unit, part in self.units:
            if self.cfg.dist.defer_reduce_scatter:
                unit.set_requires_gradient_sync(part not in pending, recurse=False)
            elif self.cfg.dist.mesh == "hsdp":
                unit.set_requires_all_reduce(part not in pending, recurse=False)
        terms = self.model(batch, **loss_kwargs)
        if terms["loss"].requires_grad:  # not so for a World-only micro-batch while the World is frozen
            (terms["loss"] * scale).backward()
        return {k: v.detach() for k, v in terms.items()}

    def optimizer_step(self, skip: bool | torch.Tensor = False) -> StepReport:
        """Clip, AdamW and the LR step, or no update where ``skip`` (bool or device bool tensor) or a non-finite
        norm says so: decided on the device with the fused optimiser, by one host read otherwise."""
        lr = self.optimizer.param_groups[0]["lr"]
        norm = global_grad_norm(self.params, self.env.device).to(self.env.device)
        ok = torch.isfinite(norm) & ~torch.as_tensor(skip, device=self.env.device)
        grads = [local_shard(p.grad) for p in self.params if p.grad is not None]
        if self.cfg.train.grad_clip > 0 and grads:  # torch's clip_grads_with_norm_, on the local shards
            torch._foreach_mul_(grads, (self.cfg.train.grad_clip / (norm + 1e-6)).clamp(max=1.0))
        if self.device_skip:
            fused_step_local(self.optimizer, (~ok).float())
            skipped = ~ok
        else:  # foreach / for_loop AdamW cannot take the decision as a tensor: the host reads it
            skipped = not bool(ok)
            if not skipped:
                self.optimizer.step()
        self.schedule.step()  # the LR is a function of the step, skipped or not
        self.optimizer.zero_grad(set_to_none=True)
        for unit in self.kept_gathered:  # a gathered copy left by a no-grad forward (validation, a predicted
            unit.reshard()                # World) would be stale now: the next forward gathers the new values
        if self.cfg.dist.float8:  # the next float8 all-gather's scales, one all-reduce for all weights (torchtitan)
            from torchao.float8 import precompute_float8_dynamic_scale_for_fsdp

            precompute_float8_dynamic_scale_for_fsdp(self.model)
        return StepReport(norm, skipped, lr)

    def checkpoint_states(self, trainable_only: bool = False) -> dict:
        """What a checkpoint holds; ``trainable_only`` leaves the frozen modules to the run's init."""
        return {"model": ModelState(self.model, trainable_only), "optim": OptimizerState(self.model, self.optimizer),
                "lr_schedule": self.schedule}


def build_engine(cfg: Config, env: DistEnv, initialise: bool = True, pretrained: str | None = None) -> Engine:
    """The backend ``dist.backend`` names; ``initialise=False`` when a checkpoint will fill every value, ``pretrained``
    the Wan2.2 weights of a fresh run's World."""
    if cfg.dist.backend == "deepspeed":
        from awam_dist.distributed.deepspeed import DeepSpeedEngine  # imported only when used: deepspeed is heavy

        return DeepSpeedEngine(cfg, env, pretrained)  # initialises block by block in any case
    return FSDP2Engine(cfg, env, initialise, pretrained)
