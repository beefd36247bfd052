"""The DeepSpeed ZeRO-3 backend (``dist.backend=deepspeed``) behind the trainer interface of engine.py.

Choices, and why:

- **Partitioned construction.** AffordanceWAM initialises its weights in ``__init__``, and
  ``deepspeed.zero.Init`` used as a context partitions every submodule as soon as its own
  ``__init__`` returns, so that initialisation would see empty partitions. The model is
  therefore built on the meta device, then materialised one transformer block at a time (the
  rest of the model last): each module's parameters are initialised full-size in fp32 on the
  CPU from (``run.seed``, module name), exactly as the FSDP2 backend does, cast to the compute
  dtype, and the block is handed to ``deepspeed.zero.Init(module=block)``, which partitions
  it. No rank ever holds more than one block in full.
- **Config.** ``dist.deepspeed_config`` (JSON) holds only DeepSpeed's own settings. These
  keys come from our config and must be absent or ``"auto"`` there:
  ``train_micro_batch_size_per_gpu`` (train.micro_batch_size), ``gradient_accumulation_steps``
  (train.grad_accum), ``train_batch_size`` (their product times the world size),
  ``gradient_clipping`` (train.grad_clip), ``bf16.enabled`` (dist.param_dtype == bf16),
  ``communication_data_type`` (dist.reduce_dtype), ``zero_optimization.stage`` (3) and the
  whole ``optimizer`` section (torch's AdamW with optim.lr, betas, eps, weight_decay and
  optim.implementation: fused on CUDA, foreach elsewhere); a ``scheduler`` section is refused
  (DeepSpeed is handed our LambdaLR), and so is fp16. DeepSpeed builds the AdamW over our
  parameter groups (train/optim.py: no decay for norms, biases, modulation and embeddings).
- **Shapes.** A ZeRO-3 parameter is a 1-D placeholder outside the forward pass, so code that
  reads shapes (the decay rule of the parameter groups, the shape checks of the Wan loader)
  runs on a meta-device twin of the model with the same names; the loader's copy callback
  writes into the partitions of the real parameter of the same name.
- **LR schedule.** DeepSpeed owns the LambdaLR: it steps it only after an applied update and
  stores it in its checkpoint, so ``checkpoint_states()`` is empty.
- **Gradient accumulation.** The step's last micro-batch (nothing ``pending``) is DeepSpeed's
  accumulation boundary; ZeRO-3 reduce-scatters every micro-batch's gradients anyway, so
  ``dist.defer_reduce_scatter`` has no counterpart here. The loss is scaled by the trainer's ``scale`` and DeepSpeed's own division by
  gradient_accumulation_steps is turned off (``scale_wrt_gas=False``), so it is applied once.
  DeepSpeed 0.19.8 ZeRO-3 overwrites a gradient partition on the first backward of a step and
  adds to it afterwards; a parameter without a gradient in the first micro-batch (the Action
  Expert after a human micro-batch) would add onto the previous step's gradient. The
  partitions are therefore zeroed after every optimiser step. A parameter with no gradient in
  a whole step is updated with a zero gradient (ZeRO keeps one flat buffer); FSDP2 leaves it
  untouched. With the default 1:1 mix every step has a robot micro-batch.
- **Non-finite steps.** For bf16 and fp32, ZeRO-3 skips the update itself when the global
  gradient norm is not finite (no LR step either); ``was_step_applied()`` reports it. When the
  trainer asks for a skip (non-finite loss), the gradients are discarded without an update
  and the reported norm is nan (it is not computed).
- **Checkpoints.** ``native_save(dir)`` writes DeepSpeed's files under ``dir/deepspeed/``
  (``latest`` and ``zero3/`` with one model-states and one optimiser-states file per rank:
  fp32 master weights, AdamW moments, LR schedule, frozen parameters); DCP stores only the
  trainer's own states beside them. DeepSpeed checkpoints do not reshard: resuming on another
  world size is an error. :func:`consolidated_model_state_deepspeed` rebuilds the full fp32
  parameters in one process.
- **Not supported here** (FSDP2-only settings, refused by name): dist.mesh=hsdp (DeepSpeed's
  equivalent is ``zero_hpz_partition_size`` in the JSON), dist.activation_checkpointing,
  dist.compile, dist.defer_reduce_scatter. Under bf16 every module computes in bf16, including the time embeddings,
  heads and codec that FSDP2 keeps in fp32; the master weights are fp32.
"""

from __future__ import annotations

import json
import logging
import math
import os
from pathlib import Path

import deepspeed
import torch
import torch.distributed as dist
from deepspeed.utils import safe_get_local_fp32_param, safe_set_local_fp32_param
from deepspeed.utils.zero_to_fp32 import get_fp32_state_dict_from_zero_checkpoint

from awam_dist.config import Config, ConfigError, OptimConfig
from awam_dist.dist.checkpoint import read_meta
from awam_dist.dist.engine import StepReport, freeze
from awam_dist.dist.env import DistEnv
from awam_dist.dist.parallelize import DTYPES, blocks
from awam_dist.model.awam import AffordanceWAM
from awam_dist.model.weights import load_wan_weights
from awam_dist.train.optim import build_schedule, parameter_groups

log = logging.getLogger(__name__)

REPO = Path(__file__).resolve().parents[2]
SUBDIR = "deepspeed"  # DeepSpeed's files inside a checkpoint directory
TAG = "zero3"
AUTO = "auto"


def _fill(section: dict, key: str, value, source: str, where: str = "") -> None:
    """Set a key our config owns; the JSON may leave it out or say "auto", nothing else."""
    if section.get(key, AUTO) != AUTO:
        raise ConfigError(f"the DeepSpeed config sets {where}{key}={section[key]!r}, which comes from {source}; "
                          f"leave it out or write \"auto\"")
    section[key] = value


def _adamw(cfg: OptimConfig, device: torch.device) -> dict:
    """The optimizer section: torch's AdamW (as train/optim.py builds it for FSDP2)."""
    impl = cfg.implementation
    if impl == "auto":
        impl = "fused" if device.type == "cuda" else "foreach"
    flags = {"fused": {"fused": True}, "foreach": {"foreach": True}, "for_loop": {"foreach": False}}[impl]
    return {"type": "AdamW", "params": {"lr": cfg.lr, "betas": list(cfg.betas), "eps": cfg.eps,
                                        "weight_decay": cfg.weight_decay, "torch_adam": True, **flags}}


def deepspeed_config(cfg: Config, world_size: int, device: torch.device) -> dict:
    """The DeepSpeed config: ``dist.deepspeed_config`` with the keys our config owns filled in."""
    for key, supported in (("mesh", "fsdp"), ("activation_checkpointing", "off"), ("compile", False),
                           ("defer_reduce_scatter", False)):
        if getattr(cfg.dist, key) != supported:
            raise ConfigError(f"dist.{key}={getattr(cfg.dist, key)} is an FSDP2 setting that dist.backend=deepspeed "
                              f"does not support (set dist.{key}={supported})")
    path = Path(cfg.dist.deepspeed_config)
    path = path if path.is_absolute() else REPO / path
    if not path.is_file():
        raise ConfigError(f"dist.deepspeed_config: {path} does not exist")
    try:
        ds = json.loads(path.read_text())
    except ValueError as exc:
        raise ConfigError(f"dist.deepspeed_config: cannot parse {path}: {exc}") from exc
    for key in ("optimizer", "scheduler"):
        if key in ds:
            raise ConfigError(f"{path} has a '{key}' section; the optimiser and LR schedule come from optim.* "
                              f"(remove the section)")
    if ds.get("fp16", {}).get("enabled", False) not in (False, AUTO):
        raise ConfigError(f"{path} enables fp16; this backend trains in bf16 or fp32 (dist.param_dtype)")
    zero = ds.setdefault("zero_optimization", {})
    if zero.get("stage", AUTO) not in (3, AUTO):
        raise ConfigError(f"{path} sets zero_optimization.stage={zero['stage']}; this backend is ZeRO stage 3")

    t = cfg.train
    zero["stage"] = 3
    ds["optimizer"] = _adamw(cfg.optim, device)
    _fill(ds, "train_micro_batch_size_per_gpu", t.micro_batch_size, "train.micro_batch_size")
    _fill(ds, "gradient_accumulation_steps", t.grad_accum, "train.grad_accum")
    _fill(ds, "train_batch_size", t.micro_batch_size * t.grad_accum * world_size,
          "train.micro_batch_size x train.grad_accum x world size")
    _fill(ds, "gradient_clipping", t.grad_clip, "train.grad_clip")
    _fill(ds, "communication_data_type", cfg.dist.reduce_dtype, "dist.reduce_dtype")
    _fill(ds.setdefault("bf16", {}), "enabled", cfg.dist.param_dtype == "bf16", "dist.param_dtype", "bf16.")
    return ds


def build_partitioned_model(cfg: Config, ds_config: dict, dtype: torch.dtype, device: torch.device) -> AffordanceWAM:
    """AffordanceWAM with ZeRO-3 partitioned parameters, initialised from ``run.seed`` one block at a time."""
    with torch.device("meta"):
        model = AffordanceWAM(cfg.model)
    names = {id(module): name for name, module in model.named_modules()}
    for unit in [*blocks(model), model]:  # the last unit is everything outside the blocks
        for module in unit.modules():
            if not any(p.is_meta for p in module.parameters(recurse=False)):
                continue  # no own parameters, or already partitioned with its block
            module.to_empty(device="cpu", recurse=False)
            model.init_parameters(names[id(module)], module, cfg.run.seed)
            for key, param in module.named_parameters(recurse=False):
                module._parameters[key] = torch.nn.Parameter(param.detach().to(device, dtype), param.requires_grad)
        deepspeed.zero.Init(module=unit, config_dict_or_path=ds_config, dtype=dtype)
    return model


def _local_slice(param: torch.Tensor, full: torch.Tensor) -> torch.Tensor:
    """This rank's ZeRO-3 partition of a full-size tensor (flattened, zero-padded like DeepSpeed's partitions)."""
    part = param.ds_tensor.numel()
    rank = dist.get_rank(group=param.ds_process_group)
    flat = full.detach().reshape(-1)
    flat = torch.nn.functional.pad(flat, (0, part * dist.get_world_size(group=param.ds_process_group) - flat.numel()))
    return flat[rank * part:(rank + 1) * part]


@torch.no_grad()
def copy_into_partition(param: torch.Tensor, full: torch.Tensor) -> None:
    """Copy a full-size tensor (or another partitioned parameter of the same shape) into a ZeRO-3 parameter.

    Every rank holds ``full``, so each writes its own partition of the working copy and, for a
    trainable parameter, of the fp32 master weights; nothing is communicated.
    """
    if hasattr(full, "ds_id"):  # a parameter of the model: partitions line up
        if tuple(full.ds_shape) != tuple(param.ds_shape):
            raise ValueError(f"shape {tuple(full.ds_shape)} does not fit parameter of shape {tuple(param.ds_shape)}")
        param.ds_tensor.copy_(full.ds_tensor)
        master = safe_get_local_fp32_param(full) if full.requires_grad else full.ds_tensor
    else:
        if tuple(full.shape) != tuple(param.ds_shape):
            raise ValueError(f"shape {tuple(full.shape)} does not fit parameter of shape {tuple(param.ds_shape)}")
        master = _local_slice(param, full.to(param.ds_tensor.device, torch.float32))
        param.ds_tensor.copy_(master)
    if param.requires_grad:
        safe_set_local_fp32_param(param, master.float())


class DeepSpeedEngine:
    def __init__(self, cfg: Config, env: DistEnv):
        self.cfg, self.env = cfg, env
        os.environ.setdefault("LOCAL_RANK", str(env.local_rank))  # zero.Init reads it; absent without a launcher
        deepspeed.init_distributed(dist_backend=env.backend)  # joins the process group env.setup created
        ds_config = deepspeed_config(cfg, env.world_size, env.device)
        model = build_partitioned_model(cfg, ds_config, DTYPES[cfg.dist.param_dtype], env.device)
        with torch.device("meta"):
            self.twin = AffordanceWAM(cfg.model)
        for m in (model, self.twin):
            freeze(m, cfg.train.freeze)
        params = dict(model.named_parameters())
        self.real = {id(twin): params[name] for name, twin in self.twin.named_parameters()}
        groups = [{**group, "params": [self.real[id(p)] for p in group["params"]]}
                  for group in parameter_groups(self.twin, cfg.optim.weight_decay)]
        self.model, *_ = deepspeed.initialize(
            model=model, model_parameters=groups, config=ds_config, dist_init_required=False,
            lr_scheduler=lambda opt: build_schedule(opt, cfg.optim, cfg.train.steps))
        self.module = model
        if env.is_main:
            log.info("DeepSpeed ZeRO-3 on %d rank(s), %s compute", env.world_size, cfg.dist.param_dtype)

    def load_pretrained(self, path: str) -> None:
        def copy(twin: torch.Tensor, full: torch.Tensor) -> None:
            copy_into_partition(self.real[id(twin)], self.real.get(id(full), full))

        report = load_wan_weights(self.twin, path, copy=copy)
        log.info("loaded %d Wan2.2 tensors (%s layout) from %s into the ZeRO-3 partitions; initialised: %s",
                 len(report.loaded), report.layout, path, report.initialised)

    def micro_step(self, batch: dict, scale: float, pending: frozenset[str] = frozenset(),
                   **loss_kwargs) -> dict[str, torch.Tensor]:
        # ZeRO-3 reduce-scatters every micro-batch's gradients; only the step's last one (nothing pending) is
        # DeepSpeed's accumulation boundary.
        self.model.set_gradient_accumulation_boundary(not pending)
        terms = self.model(batch, **loss_kwargs)
        if terms["loss"].requires_grad:  # not so for a World-only micro-batch while the World is frozen
            self.model.backward(terms["loss"] * scale, scale_wrt_gas=False)
        return {k: v.detach() for k, v in terms.items()}

    def optimizer_step(self, skip: bool = False) -> StepReport:
        lr = self.model.get_lr()[0]
        if skip:
            self.model.optimizer.zero_grad(set_to_none=True)
            report = StepReport(math.nan, True, lr)
        else:
            self.model.step()
            report = StepReport(float(self.model.get_global_grad_norm()), not self.model.was_step_applied(), lr)
        pass
        return report

    def checkpoint_states(self) -> dict:
        return {}  # model, optimiser and LR schedule live in DeepSpeed's own files

    def native_save(self, directory: Path) -> None:
        self.model.save_checkpoint(str(Path(directory) / SUBDIR), tag=TAG, save_latest=True)

    def native_load(self, directory: Path) -> None:
        saved = read_meta(Path(directory))["world_size"]
        if saved != self.env.world_size:
            raise RuntimeError(f"checkpoint {directory} was written by {saved} ranks and this run has "
                               f"{self.env.world_size}: DeepSpeed ZeRO-3 checkpoints do not reshard; resume on "
                               f"{saved} ranks (or export it with tools/export.py and start a new run from the weights)")
        path, _ = self.model.load_checkpoint(str(Path(directory) / SUBDIR), tag=TAG, load_optimizer_states=True,
                                             load_lr_scheduler_states=True)
        if path is None:
            raise FileNotFoundError(f"no DeepSpeed checkpoint under {Path(directory) / SUBDIR}")


def consolidated_model_state_deepspeed(checkpoint_dir: str | Path) -> dict[str, torch.Tensor]:
    """The full fp32 parameters of a checkpoint written by this backend, by module name, read in one process.

    Trainable parameters come from the fp32 master weights, frozen ones from their working copy.
    """
    ds_dir = Path(checkpoint_dir) / SUBDIR
    if not (ds_dir / TAG).is_dir():
        raise FileNotFoundError(f"{checkpoint_dir} holds no DeepSpeed checkpoint ({ds_dir / TAG} is missing)")
    state = get_fp32_state_dict_from_zero_checkpoint(str(ds_dir), tag=TAG)
    return {name: tensor.detach().float().contiguous() for name, tensor in state.items()}
