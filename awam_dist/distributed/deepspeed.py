"""The DeepSpeed ZeRO-3 backend (``dist.backend=deepspeed``) behind the trainer interface of engine.py.

- Construction: AffordanceWAM initialises itself in ``__init__``, which ``zero.Init`` as a
  context breaks (it partitions each submodule as its ``__init__`` returns). The model is
  built on the meta device and materialised one transformer block at a time (the rest last):
  each module is initialised in fp32 on the CPU from (run.seed, module name), like FSDP2's,
  cast to the compute dtype and partitioned by ``zero.Init(module=block)``. No rank ever
  holds more than one full block.
- Config: the JSON (``dist.deepspeed_config``) holds DeepSpeed's own settings. Filled in from
  ours, and so absent or "auto" there: train_micro_batch_size_per_gpu, gradient_accumulation_steps,
  train_batch_size, gradient_clipping (train.*), bf16.enabled (dist.param_dtype),
  communication_data_type (dist.reduce_dtype) and zero_optimization.stage (3). The optimiser
  is ours (:class:`PartAdamW`, torch's AdamW from optim.*, fused on CUDA), handed to DeepSpeed;
  an optimizer or scheduler section and fp16 are refused.
  configs/deepspeed/zero3.json is sized for awam_5b on 64 GPUs: overlapped 5e7-element
  reduce and prefetch buckets, tensors under 1e5 elements (norms, biases, modulation) kept
  gathered, fp32 gradient accumulation.
- ZeRO-3 parameters are 1-D placeholders outside the forward, so shape-reading code (the
  no-decay rule of distributed/optim.py's parameter groups, the Wan loader's checks) runs on a
  meta-device twin with the same names, and the loader writes into the real partitions.
- DeepSpeed owns the LambdaLR (warmup, then constant or cosine) and checkpoints it, so
  ``checkpoint_states()`` is empty; it steps it after applied updates only, and the engine
  steps it on skipped ones, so the LR stays a function of the step.
- The loss is scaled by the trainer's ``scale`` with DeepSpeed's own division turned off.
  DeepSpeed 0.19.8 ZeRO-3 copies a gradient partition on a step's first backward and adds
  afterwards, so a parameter idle in the first micro-batch (the Action Expert after a human
  one) would add onto the previous step's gradient: the partitions are zeroed after every
  step.
- Idle parts: ZeRO-3 keeps a group's parameters as one flat fp32 partition with one AdamW
  state and hands it a (zero) gradient every step. The parameter groups are split by model
  part (world, action, codec) and :class:`PartAdamW` leaves the groups of parts that ran in no
  micro-batch of the step untouched, as torch's AdamW leaves a parameter without a gradient
  under FSDP2: no step count, no moment decay, no weight decay, and the state is created at
  the part's first gradient (the Action Expert after codec calibration and World-only warmup
  gets the bias correction of its own first step).
- Non-finite gradients: ZeRO-3 skips the update (and the LR step) itself, in bf16 and fp32;
  ``was_step_applied()`` reports it. A skip the trainer asks for (non-finite loss) discards
  the gradients and reports a nan norm (not computed).
- Checkpoints: ``native_save`` writes ``<checkpoint>/deepspeed/{latest, zero3/}`` (per rank:
  fp32 master weights, AdamW moments, LR schedule, frozen parameters); DCP keeps only the
  trainer's states beside them. No resharding: another world size is an error.
  :func:`consolidated_model_state_deepspeed` rebuilds the full fp32 parameters in one process.
- Refused (FSDP2 settings): dist.mesh=hsdp (DeepSpeed's hpZ, ``zero_hpz_partition_size``, is
  the analogue; load_pretrained refuses it), dist.activation_checkpointing, dist.compile,
  dist.defer_reduce_scatter. Under bf16 all modules compute in bf16, also the time
  embeddings, heads and codec that FSDP2 keeps in fp32, and frozen parameters (train.freeze)
  have no fp32 master: they are stored and exported bf16-rounded.
- On CPU, DeepSpeed's shared-memory all-reduce op is not built (:func:`skip_shared_memory_comm_op`):
  ZeRO-3 does not use it, and its JIT build hung every run after a run killed during it.
"""

from __future__ import annotations

import json
import logging
import math
import os
import warnings
from pathlib import Path

import deepspeed
import torch
import torch.distributed as dist
from deepspeed.utils import safe_get_local_fp32_param, safe_set_local_fp32_param
from deepspeed.utils.zero_to_fp32 import get_fp32_state_dict_from_zero_checkpoint

from awam_dist.config import Config, ConfigError
from awam_dist.distributed.env import DistEnv
from awam_dist.distributed.interface import StepReport, freeze
from awam_dist.distributed.parallelize import DTYPES, blocks
from awam_dist.distributed.verify import read_meta
from awam_dist.model.awam import AffordanceWAM
from awam_dist.model.weights import StoredTensor, load_wan_weights
from awam_dist.distributed.optim import build_schedule, implementation_flags, parameter_groups

log = logging.getLogger(__name__)
# DeepSpeed 0.19.8 calls these deprecated collectives on every step.
warnings.filterwarnings("ignore", message=r"`torch\.distributed\.(all_gather_into_tensor|reduce_scatter_tensor)` is "
                        r"deprecated", category=FutureWarning)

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


class PartAdamW(torch.optim.AdamW):
    """torch's AdamW that skips the parameter groups of the model parts in ``idle`` (see the module docstring)."""

    idle: frozenset[str] = frozenset()

    @torch.no_grad()
    def step(self, closure=None):
        hidden = [(p, p.grad) for group in self.param_groups if group.get("part") in self.idle for p in group["params"]]
        for p, _ in hidden:
            p.grad = None  # AdamW leaves a parameter without a gradient as it is
        try:
            return super().step(closure)
        finally:
            for p, grad in hidden:
                p.grad = grad


def part_groups(model: torch.nn.Module, weight_decay: float) -> list[dict]:
    """distributed/optim.py's decay / no-decay groups, each split by model part (the top-level module name)."""
    part_of = {id(p): name.split(".")[0] for name, p in model.named_parameters()}
    groups = []
    for group in parameter_groups(model, weight_decay):
        for part in dict.fromkeys(part_of[id(p)] for p in group["params"]):
            groups.append({**group, "params": [p for p in group["params"] if part_of[id(p)] == part], "part": part})
    return groups


def deepspeed_config(cfg: Config, world_size: int, device: torch.device) -> dict:
    """The DeepSpeed config: ``dist.deepspeed_config`` with the keys our config owns filled in."""
    for key, supported in (("mesh", "fsdp"), ("activation_checkpointing", "off"), ("compile", False),
                           ("defer_reduce_scatter", False), ("float8", False)):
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
    ds["zero_allow_untested_optimizer"] = True  # PartAdamW is torch's AdamW (DeepSpeed checks the exact type)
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
    for module in model.modules():  # buffers (the codec's measured scale) stay whole on every rank
        if module._buffers:
            for key, buffer in module.named_buffers(recurse=False):
                module._buffers[key] = torch.empty_like(buffer, device=device)
            module.reset_buffers()
    return model


def _local_slice(param: torch.Tensor, full: torch.Tensor | StoredTensor) -> torch.Tensor:
    """This rank's ZeRO-3 partition of a full-size tensor (flattened, zero-padded like DeepSpeed's partitions).

    A tensor still in its file is read only over the rows that hold this rank's flat range.
    """
    part = param.ds_tensor.numel()
    start = dist.get_rank(group=param.ds_process_group) * part
    if isinstance(full, StoredTensor):
        numel = math.prod(full.shape)
        row = numel // full.shape[0] if full.shape and full.shape[0] else max(numel, 1)
        first, last = min(start, numel) // row, -(-min(start + part, numel) // row)
        flat = full.rows(first, last).reshape(-1) if full.shape else full.read().reshape(-1)
        start -= first * row
    else:
        flat = full.detach().reshape(-1)
    flat = flat[start:start + part]
    return torch.nn.functional.pad(flat, (0, part - flat.numel()))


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
        master = _local_slice(param, full).to(param.ds_tensor.device, torch.float32)
        param.ds_tensor.copy_(master)
    if param.requires_grad:
        safe_set_local_fp32_param(param, master.float())


def skip_shared_memory_comm_op() -> None:
    """Keep DeepSpeed's CPU backend from JIT-compiling its shared-memory all-reduce op in ``init_distributed``.

    Only DeepSpeed's inference all-reduce uses that op (``deepspeed_shm_comm``), not ZeRO-3. Building it takes
    35-85 s on 2 cores for every new install, inside the first run, and a run killed during the build leaves
    torch's extension lock behind, on which every later run waits forever. Marking the op incompatible is
    DeepSpeed's own way of skipping an op (``build_shm_op`` then returns None).
    """
    deepspeed.ops.__compatible_ops__["deepspeed_shm_comm"] = False


class DeepSpeedEngine:
    def __init__(self, cfg: Config, env: DistEnv, pretrained: str | None = None):
        self.cfg, self.env = cfg, env
        os.environ.setdefault("LOCAL_RANK", str(env.local_rank))  # zero.Init reads it; absent without a launcher
        if env.device.type == "cpu":
            skip_shared_memory_comm_op()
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
                  for group in part_groups(self.twin, cfg.optim.weight_decay)]
        if not groups:
            raise ValueError("the model has no trainable parameters")
        self.optimizer = PartAdamW(groups, lr=cfg.optim.lr, betas=tuple(cfg.optim.betas), eps=cfg.optim.eps,
                                   **implementation_flags(cfg.optim))
        self.parts = frozenset(group["part"] for group in groups)
        self.ran: set[str] = set()  # the parts that ran in this step's micro-batches so far
        self.model, *_ = deepspeed.initialize(
            model=model, optimizer=self.optimizer, config=ds_config, dist_init_required=False,
            lr_scheduler=lambda opt: build_schedule(opt, cfg.optim, cfg.train.steps))
        self.module = model
        if env.is_main:
            log.info("DeepSpeed ZeRO-3 on %d rank(s), %s compute", env.world_size, cfg.dist.param_dtype)
        if pretrained:
            self.load_pretrained(pretrained)

    def load_pretrained(self, path: str) -> None:
        if any(getattr(p, "ds_secondary_tensor", None) is not None for p in self.module.parameters()):
            raise NotImplementedError("loading Wan weights writes each rank's ZeRO-3 partition directly and does not "
                                      "update hpZ's secondary partitions; unset zero_hpz_partition_size")

        def copy(twin: torch.Tensor, full: torch.Tensor) -> None:
            copy_into_partition(self.real[id(twin)], self.real.get(id(full), full))

        self.load_report = load_wan_weights(self.twin, path, copy=copy)
        log.info("loaded %d Wan2.2 tensors (%s layout) from %s into the ZeRO-3 partitions, %.1f MiB read by this "
                 "rank; initialised: %s", len(self.load_report.loaded), self.load_report.layout, path,
                 self.load_report.bytes_read / 2**20, self.load_report.initialised)

    def micro_step(self, batch: dict, scale: float, pending: frozenset[str] = frozenset(),
                   runs: frozenset[str] = frozenset({"world", "action", "codec"}), **loss_kwargs) -> dict[str, torch.Tensor]:
        self.ran |= runs
        # ZeRO-3 reduce-scatters every micro-batch's gradients; only the step's last one (nothing pending) is
        # DeepSpeed's accumulation boundary.
        self.model.set_gradient_accumulation_boundary(not pending)
        terms = self.model(batch, **loss_kwargs)
        if terms["loss"].requires_grad:  # not so for a World-only micro-batch while the World is frozen
            self.model.backward(terms["loss"] * scale, scale_wrt_gas=False)
        return {k: v.detach() for k, v in terms.items()}

    def optimizer_step(self, skip: bool | torch.Tensor = False) -> StepReport:
        lr = self.model.get_lr()[0]
        if bool(skip):  # read on the host (a device tensor from the trainer): ZeRO-3 reads its own norm anyway
            self.model.optimizer.zero_grad(set_to_none=True)
            report = StepReport(math.nan, True, lr)
        else:
            self.optimizer.idle = self.parts - self.ran
            self.model.step()
            report = StepReport(float(self.model.get_global_grad_norm()), not self.model.was_step_applied(), lr)
        if report.skipped:  # the LR is a function of the step, skipped or not (DeepSpeed only counts updates)
            self.model.lr_scheduler.step()
        self.model.optimizer.grad_partitions_flat_buffer.zero_()  # see the module docstring
        self.ran = set()
        return report

    def checkpoint_states(self, trainable_only: bool = False) -> dict:
        return {}  # model, optimiser and LR schedule live in DeepSpeed's own files (run.init_from is FSDP2-only)

    def native_save(self, directory: Path) -> None:
        self.model.save_checkpoint(str(Path(directory) / SUBDIR), tag=TAG, save_latest=True)

    def native_load(self, directory: Path) -> None:
        saved = read_meta(Path(directory))["world_size"]
        if saved != self.env.world_size:
            raise RuntimeError(f"checkpoint {directory} was written by {saved} ranks and this run has "
                               f"{self.env.world_size}: DeepSpeed ZeRO-3 checkpoints do not reshard to another world "
                               f"size; resume on {saved} ranks")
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
