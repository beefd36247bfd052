"""Typed configuration: dataclass schema, YAML + ``dotted.key=value`` overrides via omegaconf.

``load_config(path, overrides)`` reads a YAML file, or several merged in order (each may list
other YAML files under ``defaults:``, merged first, paths relative to the file; an ablation
file is such a later layer), applies overrides, validates
everything against the schema and returns plain dataclass objects. Every error names the
offending key: an unknown key also lists the valid keys at its level, a wrong type names the
expected type, and a required value left out (``???`` in the schema) is reported by path.

Model sizes are required values (each model YAML states them); switches, loss weights and
numerical constants have the defaults of the paper's configuration.
"""

from __future__ import annotations

import dataclasses
import difflib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import MISSING, DictConfig, ListConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException



class ConfigError(ValueError):
    """A configuration file or override does not fit the schema."""


@dataclass
class WorldConfig:
    """World Expert (Wan2.2 DiT) sizes."""

    dim: int = MISSING
    ffn_dim: int = MISSING
    num_layers: int = MISSING
    num_heads: int = MISSING
    freq_dim: int = 256
    text_dim: int = MISSING
    eps: float = 1e-6
    rope_theta: float = 10000.0
    cross_attn_norm: bool = True


@dataclass
class ActionConfig:
    """Action Expert sizes. Its joint-attention q/k/v live in the World's heads x head_dim space."""

    enabled: bool = True
    dim: int = MISSING
    ffn_dim: int = MISSING
    num_layers: int = MISSING
    chunk: int = 12  # T_A
    action_dim: int = 7  # d_A
    state_dim: int = 7  # proprio state s (end-effector position 3, orientation 3, gripper 1)
    freq_dim: int = 256
    cross_head_dim: int = 128  # text cross-attention heads are dim / cross_head_dim


@dataclass
class CodecConfig:
    """Scalar Affordance codec: 12 full-frame fields <-> latent slots on the latent grid."""

    latent_channels: int = MISSING  # C_afd
    channels: list[int] = MISSING  # one stride-2 stage per entry; 2 ** len == image / latent size
    # The afd flow target is the RMS-normalised latent minus the empty field's code, divided by the RMS of that
    # difference on the data (as Stable Diffusion's VAE scaling factor), so that the field's structure, not the
    # constant empty code, carries the unit scale; false: the RMS-normalised latent itself (model/codec.py)
    centre_and_scale: bool = True
    # null: the scale measured at the end of codec calibration and carried in the weights; a number overrides it
    latent_scale: float | None = None


@dataclass
class StreamsConfig:
    """Which World streams exist, and the ablation switches of docs/design.md#ablations."""

    afd: bool = True
    heat: bool = True
    heat_to_action: bool = False  # ablation: action tokens also attend to heat tokens
    late_fusion: bool = False  # ablation: only the last Action block reads the World (its last layer)
    independent_pipeline: bool = False  # ablation: action reads a completed, detached World only


@dataclass
class LossConfig:
    rgb: float = 1.0
    afd: float = 0.2
    heat: float = 0.5
    rec: float = 0.1
    action: float = 1.0
    tau_shift: float = 1.0  # timestep shift applied to tau ~ U(0, 1) during training
    # (tau_A, chunk noise) draws per robot clip: the World runs once per clip and the Action Expert once per draw,
    # reading that clip's World keys/values (model/awam.py); the World is most of a step's cost (train/flops.py)
    action_samples: int = 1


@dataclass
class ModelConfig:
    """Shapes follow docs/design.md#shapes: latent slots = history_slots + future_slots."""

    latent_channels: int = MISSING  # video VAE z_dim
    latent_height: int = MISSING
    latent_width: int = MISSING
    image_height: int = MISSING  # frame size of the affordance fields
    image_width: int = MISSING
    history_slots: int = 2  # frame 0 and frames 1-4
    future_slots: int = 3
    frames_per_slot: int = 4  # VAE temporal stride
    history_frames: int = 5  # P observed frames
    patch_size: list[int] = field(default_factory=lambda: [1, 2, 2])
    max_text_tokens: int = 512
    world: WorldConfig = field(default_factory=WorldConfig)
    action: ActionConfig = field(default_factory=ActionConfig)
    codec: CodecConfig = field(default_factory=CodecConfig)
    streams: StreamsConfig = field(default_factory=StreamsConfig)
    loss: LossConfig = field(default_factory=LossConfig)


@dataclass
class RunConfig:
    """Where a run lives and how it starts."""

    dir: str = "runs/default"  # config.yaml, metrics.jsonl, checkpoints/
    seed: int = 0  # everything random in a run (init, data, noise) derives from it
    resume: str = "auto"  # auto: newest complete checkpoint in dir/checkpoints if any; never; or a checkpoint path
    wan_weights: str | None = None  # local Wan2.2-TI2V-5B weights (file or directory) for a fresh run's World
    init_from: str | None = None  # a fresh run's model weights: a checkpoint directory or exported .safetensors


@dataclass
class TrainConfig:
    steps: int = 1000  # optimiser steps of the whole run (schedules span them)
    stop_at: int = 0  # end this launch after this many steps, with a checkpoint (0 = steps); for timed allocations
    micro_batch_size: int = 1  # samples per rank per micro-batch
    grad_accum: int = 2  # micro-batches per optimiser step (1 human + 1 robot by default)
    grad_clip: float = 1.0  # global gradient-norm clip; 0 disables clipping (the norm is still logged)
    max_skipped_in_row: int = 5  # consecutive non-finite steps before the run stops
    freeze: list[str] = field(default_factory=list)  # top-level modules kept fixed (Stage II: [world]); _resolve_freeze


@dataclass
class OptimConfig:
    """AdamW with linear warmup, then constant or cosine decay to min_lr_ratio * lr."""

    lr: float = 1e-4
    weight_decay: float = 0.01
    betas: list[float] = field(default_factory=lambda: [0.9, 0.999])
    eps: float = 1e-8
    warmup_steps: int = 0
    schedule: str = "constant"  # constant | cosine
    min_lr_ratio: float = 0.0
    implementation: str = "auto"  # auto (= fused: the skip decided on the device) | fused | foreach | for_loop


@dataclass
class CheckpointConfig:
    every: int = 500  # optimiser steps between saves (the last step is always saved)
    keep: int = 3  # complete checkpoints kept; older ones are deleted
    async_save: bool = False  # FSDP2 only: write in the background while training goes on
    # metrics.jsonl key that picks checkpoints/best: val/<part>/<source or kind>/<term> (train/validation.py), by
    # default the paper's, the held-out action loss over the whole validation set; "" = none
    best_metric: str = "val/all/robot/loss_action"
    best_mode: str = "min"  # min | max: which value of best_metric is best


@dataclass
class DistConfig:
    backend: str = "fsdp2"  # fsdp2 | deepspeed
    mesh: str = "fsdp"  # fsdp: shard over all ranks; hsdp: replicate across groups, shard within one
    shard_size: int = 0  # hsdp: ranks per shard group; 0 = ranks per node (LOCAL_WORLD_SIZE)
    device: str = "auto"  # auto (cuda if available) | cpu | cuda
    param_dtype: str = "bf16"  # FSDP2 compute dtype of the blocks: bf16 | fp32
    reduce_dtype: str = "fp32"  # gradient reduction dtype: fp32 | bf16
    frozen_dtype: str = "bf16"  # FSDP2: storage of train.freeze modules (no fp32 master for weights that never change)
    activation_checkpointing: str = "off"  # off | full | selective
    compile: bool = False  # per-block torch.compile, fullgraph (CUDA, or CPU with inductor); text then bucketed
    float8: bool = False  # torchao float8 linears in the World blocks + FSDP2 float8 all-gather (CUDA H100+ only)
    reshard_after_forward: bool = True  # free gathered parameters after each block's forward
    # The Action Expert's blocks are small (1024 wide, a fifth of a World block): consecutive blocks sharded together
    # make fewer, larger all-gathers (0 = all its blocks in one unit), and kept gathered from forward to backward they
    # are not gathered again for backward (memory: the units' full compute-dtype size; tools/memory_plan.py counts it).
    action_unit_blocks: int = 1
    action_reshard_after_forward: bool = True
    defer_reduce_scatter: bool = False  # reduce gradients only on a unit's last micro-batch (costs unsharded grads)
    deepspeed_config: str = "configs/deepspeed/zero3.json"  # relative to the repository or absolute
    timeout_s: int = 1800  # collective timeout


@dataclass
class TargetConfig:
    """Affordance-target settings (``data.targets``; data/targets.py uses them)."""

    point_sigma: float = 0.02  # default point sigma, as a fraction of the frame diagonal
    box_sigma_scale: float = 0.25  # box Gaussian sigma per axis = scale * box side
    mask_sigma: float = 0.01  # mask blur sigma, as a fraction of the frame diagonal
    min_sigma_px: float = 1.0  # floor on every sigma, in pixels
    align_tolerance: float = 0.5  # max |annotation time - frame time|, in median clip-frame spacings
    max_gap: int = 2  # longest run of unannotated frames filled by interpolation
    alpha_max: float = 0.6  # heatmap opacity where the field is 1
    max_camera_motion_px: float = 4.0  # camera-shake filter: max per-frame translation, pixels
    motion_downsample: int = 2  # block-average factor before phase correlation
    central_fraction: float = 0.75  # side fraction of the central region (0.75^2 = 9/16 of the area)
    max_outside_fraction: float = 0.0  # central filter: tolerated fraction of valid frames peaking outside


@dataclass
class DataSourceConfig:
    """One data set: webdataset shards of one kind, mixed with the others of its kind by weight."""

    name: str = MISSING
    kind: str = MISSING  # human | robot
    shards: list[str] = MISSING  # glob or {a..b} patterns of tar files
    weight: float = 1.0
    has_affordance: bool = True  # false: robot clips without afd/heat labels (Stage II; the frozen World fills them)
    # {state: LAYOUT, action: LAYOUT} (awam_dist/data/layout.py): how awam-build-lerobot --config maps this source's
    # vectors into the model's (its --state/--action override it); the built shards and stats.json record it
    layout: dict[str, str] = field(default_factory=dict)


@dataclass
class DataConfig:
    """The micro-batch source and the human/robot mix (docs/design.md#the-spmd-rule, docs/design.md#loading)."""

    source: str = "synthetic"  # synthetic: deterministic shaped batches; shards: data.sources
    robot_fraction: float = 0.5  # share of robot micro-batches (paper: 1:1)
    text_tokens: int = 16  # synthetic text length
    # Text padded (masked) to the smallest of these lengths that holds it, so compiled blocks see a few static shapes;
    # [] = the longest in the batch (with dist.compile: DEFAULT_TEXT_BUCKETS). Capped at model.max_text_tokens.
    text_buckets: list[int] = field(default_factory=list)
    sources: list[DataSourceConfig] = field(default_factory=list)
    stats: list[str] = field(default_factory=list)  # normalisation statistics files (stats.json); empty = none
    num_workers: int = 0  # DataLoader workers per rank and kind
    max_bad_in_a_row: int = 20  # consecutive bad samples on one reader before the run stops
    shuffle_buffer: int = 64  # samples per source and reader
    affordance_optional: bool = False  # robot samples may lack afd/heat (Stage II)
    human_subset: float = 1.0  # fraction of every human source's shards read (a fixed, nested subset; data/subset.py)
    validation: list[DataSourceConfig] = field(default_factory=list)  # held-out sources (log.val_every)
    val_clips: int = 2000  # the fixed validation set: clips of data.validation, stratified by source; 0 = every clip
    holdout: float = 0.0  # fraction of every training source's shards held out for validation (data/subset.py)
    # A robot clip with no annotated future field (no valid interaction annotation): "filter" drops it at build time
    # (the paper's quality control, counted in the build report), "mask" keeps it for its actions with no affordance
    # loss (data/clips.py, data/batches.py). Training masks such a clip either way.
    invalid_affordance: str = "filter"
    targets: TargetConfig = field(default_factory=TargetConfig)  # affordance target construction (builders)


STAGES = ("stage1", "stage2")


@dataclass
class Ramp:
    """A value from ``start`` to ``end`` linearly over ``steps`` updates, ``delay`` updates into the Action phase."""

    start: float = 0.0
    end: float = 1.0
    steps: int = 0  # 0: ``end`` from the first Action update on
    delay: int = 0

    def at(self, t: int) -> float:
        """The value ``t`` updates into the Action phase (t < 0: before it, ``start``)."""
        if t < self.delay:
            return self.start
        if self.steps <= 0 or t >= self.delay + self.steps:
            return self.end
        return self.start + (self.end - self.start) * (t - self.delay) / self.steps


@dataclass
class ScheduleConfig:
    """The curriculum (train/schedule.py explains it); defaults: Stage I with no curriculum (always joint, lambda 1)."""

    stage: str = "stage1"  # stage1 | stage2
    calibration_steps: int = 0
    world_warmup_steps: int = 0
    lambda_action: Ramp = field(default_factory=lambda: Ramp(0.0, 1.0, 0))
    p_joint: Ramp = field(default_factory=lambda: Ramp(1.0, 1.0, 0))
    p_sync: Ramp = field(default_factory=lambda: Ramp(0.0, 0.0, 0))
    p_predicted_world: Ramp = field(default_factory=lambda: Ramp(0.0, 0.0, 0))
    predicted_world_steps: int = 0  # Euler steps of a predicted World; 0 = sampler.world_steps (as inference)
    stage2_predicted_fraction: float = 0.25
    # Stage II's action flow times: "independent" draws tau_A apart from tau_W; "inference" trains the times the
    # sampler evaluates: tau_A = tau_W on the noisy-World samples (the joint phase's shared grid) and the
    # refinement's range (0, sampler.refine_strength] on the predicted-World ones (train/schedule.py)
    stage2_action_times: str = "independent"


TIMESTEPS = ("shared", "separate")


@dataclass
class SamplerConfig:
    """Inference schedules (infer/sampler.py); training's predicted Worlds use the same World schedule.

    ``timesteps: shared`` runs the joint phase on the World's grid (tau_A = tau_W at every step,
    the synchronised timesteps the Stage I curriculum trains toward); ``separate`` gives the
    Action its own ``action_steps``/``action_shift`` schedule beside the World's. The Action's own
    shift also serves wherever no noisy World runs beside it: the independent pipeline's Action
    phase and the refinement (``refine_steps`` from ``refine_strength`` down to 0).
    """

    world_steps: int = 35
    world_shift: float = 5.0  # Wan2.2-TI2V-5B's sampling shift
    timesteps: str = "shared"  # shared | separate
    action_steps: int = 35  # separate schedule, independent pipeline
    action_shift: float = 1.0  # separate schedule, independent pipeline, refinement
    refine_strength: float = 0.25  # re-noise the chunk to this tau, then integrate to 0
    refine_steps: int = 8  # 0: no refinement
    # std of the Gaussian noise the chunk starts from and is re-noised with: 1 is the prior the Action Expert trained
    # on; below 1 samples at a lower temperature, nearer the conditional mean (docs/benchmarks.md#policy-benchmark)
    action_noise: float = 1.0

    def check(self) -> None:
        """ValueError naming the field for values the types cannot rule out."""
        if self.world_steps < 1 or self.action_steps < 1 or self.refine_steps < 0:
            raise ValueError("world_steps and action_steps must be >= 1 and refine_steps >= 0")
        if self.world_shift <= 0 or self.action_shift <= 0:
            raise ValueError("world_shift and action_shift must be positive")
        if not 0 < self.refine_strength <= 1:
            raise ValueError("refine_strength must lie in (0, 1]")
        if not 0 <= self.action_noise <= 1:
            raise ValueError("action_noise must lie in [0, 1]")
        if self.timesteps not in TIMESTEPS:
            raise ValueError(f"timesteps is {self.timesteps!r}; valid values: {', '.join(TIMESTEPS)}")


@dataclass
class LogConfig:
    """Observability beyond metrics.jsonl: Weights & Biases, validation losses, previews."""

    wandb: str = "offline"  # offline (no network; `wandb sync` later) | online | disabled
    wandb_project: str = "affordance-wam"
    every: int = 1  # optimiser steps between host reads of the step metrics (rows for every step; GPU: 10-50)
    val_every: int = 0  # optimiser steps between validations (data.validation's fixed set and the holdout; 0: never)
    val_batch_size: int = 0  # clips per validation forward on each rank; 0 = train.micro_batch_size
    val_time_budget: float = 0.05  # warn when a validation takes more than this share of the training time before it
    preview_every: int = 0  # optimiser steps between preview PNGs of a validation clip (0: never)
    preview_world_steps: int = 8  # Euler steps of the preview's predicted World
    encoders: str = ""  # saved encoders (with vae/) to decode previews; "" = found beside the validation shards


@dataclass
class Config:
    """The whole run."""

    model: ModelConfig = field(default_factory=ModelConfig)
    run: RunConfig = field(default_factory=RunConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    dist: DistConfig = field(default_factory=DistConfig)
    data: DataConfig = field(default_factory=DataConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    sampler: SamplerConfig = field(default_factory=SamplerConfig)  # inference, and training's predicted Worlds
    log: LogConfig = field(default_factory=LogConfig)


# String-valued keys and the values they accept.
CHOICES = {
    "optim.schedule": ("constant", "cosine"),
    "optim.implementation": ("auto", "fused", "foreach", "for_loop"),
    "dist.backend": ("fsdp2", "deepspeed"),
    "dist.mesh": ("fsdp", "hsdp"),
    "dist.device": ("auto", "cpu", "cuda"),
    "dist.param_dtype": ("bf16", "fp32"),
    "dist.reduce_dtype": ("fp32", "bf16"),
    "dist.frozen_dtype": ("bf16", "fp32"),
    "dist.activation_checkpointing": ("off", "full", "selective"),
    "data.source": ("synthetic", "shards"),
    "data.invalid_affordance": ("filter", "mask"),
    "checkpoint.best_mode": ("min", "max"),
    "log.wandb": ("offline", "online", "disabled"),
    "schedule.stage2_action_times": ("independent", "inference"),
}


def _check_keys(node: Any, schema: type, path: str) -> None:
    """Reject keys the schema does not know, naming the valid ones."""
    if not isinstance(node, DictConfig):
        return
    types = typing.get_type_hints(schema)
    for key in node.keys():
        where = f"{path}.{key}" if path else str(key)
        if key not in types:
            close = difflib.get_close_matches(str(key), types, n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            level = f" under '{path}'" if path else ""
            raise ConfigError(f"unknown config key '{where}'{hint}; valid keys{level}: {', '.join(sorted(types))}")
        if dataclasses.is_dataclass(types[key]):
            _check_keys(node[key], types[key], where)


def _read_yaml(path: Path, seen: tuple[Path, ...] = ()) -> DictConfig:
    path = path.resolve()
    if path in seen:
        raise ConfigError(f"config files include each other in a cycle: {' -> '.join(map(str, seen + (path,)))}")
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        raw = OmegaConf.load(path)
    except Exception as exc:  # yaml parse errors come in several types
        raise ConfigError(f"cannot parse config file {path}: {exc}") from exc
    if not isinstance(raw, DictConfig):
        raise ConfigError(f"config file {path} must hold a mapping at top level")
    defaults = raw.pop("defaults", [])
    if isinstance(defaults, str):
        defaults = [defaults]
    if not isinstance(defaults, (list, ListConfig)):
        raise ConfigError(f"'defaults' in {path} must be a list of YAML paths relative to the file")
    merged = OmegaConf.create()
    for item in defaults:
        merged = OmegaConf.merge(merged, _read_yaml(path.parent / str(item), seen + (path,)))
    return OmegaConf.merge(merged, raw)


def _overrides(items: list[str]) -> DictConfig:
    for item in items:
        if "=" not in item:
            raise ConfigError(f"override '{item}' is not of the form dotted.key=value")
    try:
        return OmegaConf.from_dotlist(list(items))
    except OmegaConfBaseException as exc:
        raise ConfigError(f"cannot parse overrides {items}: {exc}") from exc


def load_config(path: str | Path | list[str | Path] | None = None,
                overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Load ``path`` (optional; a list is merged in order) plus ``overrides`` into a validated :class:`Config`."""
    paths = [] if path is None else list(path) if isinstance(path, (list, tuple)) else [path]
    user = OmegaConf.create()
    for item in paths:
        user = OmegaConf.merge(user, _read_yaml(Path(item)))
    user = OmegaConf.merge(user, _overrides(list(overrides)))
    _check_keys(user, Config, "")
    schema = OmegaConf.structured(Config)
    try:
        merged = OmegaConf.merge(schema, user)
    except OmegaConfBaseException as exc:
        key = getattr(exc, "full_key", None) or "?"
        reason = str(exc).splitlines()[0]
        raise ConfigError(f"invalid value for config key '{key}': {reason}") from exc
    missing = sorted(OmegaConf.missing_keys(merged))
    if missing:
        raise ConfigError(f"required config values missing: {', '.join(missing)}")
    config = OmegaConf.to_object(merged)
    _validate(config)
    return config


def _validate(cfg: Config) -> None:
    """Cross-field checks that types alone cannot express."""
    for key, allowed in CHOICES.items():
        section, name = key.split(".")
        value = getattr(getattr(cfg, section), name)
        if value not in allowed:
            raise ConfigError(f"config key '{key}' is {value!r}; valid values: {', '.join(allowed)}")
    for key in ("train.steps", "train.micro_batch_size", "train.grad_accum", "checkpoint.every", "checkpoint.keep",
                "log.every"):
        section, name = key.split(".")
        if getattr(getattr(cfg, section), name) < 1:
            raise ConfigError(f"config key '{key}' must be at least 1")
    if cfg.dist.action_unit_blocks < 0:
        raise ConfigError("config key 'dist.action_unit_blocks' must be >= 0 (0: every Action block in one unit)")
    if not 0 <= cfg.train.stop_at <= cfg.train.steps:
        raise ConfigError("config key 'train.stop_at' must lie in [0, train.steps]")
    if cfg.dist.float8 and cfg.dist.device == "cpu":
        raise ConfigError("dist.float8=true needs a CUDA GPU with float8 matmuls (H100 or newer); dist.device is cpu")
    if not 0.0 <= cfg.data.robot_fraction <= 1.0:
        raise ConfigError("config key 'data.robot_fraction' must lie in [0, 1]")
    _validate_sources(cfg.data)
    _resolve_freeze(cfg)
    validates = bool(cfg.data.validation) or (cfg.data.holdout > 0 and cfg.data.source == "shards")
    if (cfg.log.val_every or cfg.log.preview_every) and not validates:
        raise ConfigError("log.val_every / log.preview_every need held-out data: data.validation or data.holdout")
    if not 0 <= cfg.data.holdout < 1:
        raise ConfigError("config key 'data.holdout' must lie in [0, 1)")
    if cfg.data.val_clips < 0 or cfg.log.val_batch_size < 0 or not cfg.log.val_time_budget > 0:
        raise ConfigError("data.val_clips and log.val_batch_size must be >= 0 (0: every clip; the micro-batch "
                          "size) and log.val_time_budget > 0")
    _check_best_metric(cfg)
    try:
        _check_schedule(cfg.schedule)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    try:
        cfg.sampler.check()
    except ValueError as exc:
        raise ConfigError(f"sampler: {exc}") from None
    if cfg.schedule.stage == "stage2" and cfg.schedule.stage2_action_times == "inference" and (
            cfg.sampler.timesteps != "shared" or not cfg.sampler.refine_steps):
        raise ConfigError("schedule.stage2_action_times: inference trains the times of inference's joint phase on "
                          "the World's grid and of its refinement, so it needs sampler.timesteps: shared and "
                          "sampler.refine_steps > 0")
    if cfg.schedule.predicted_world_steps > cfg.sampler.world_steps:
        raise ConfigError("schedule.predicted_world_steps exceeds sampler.world_steps: a predicted World in "
                          "training may take fewer steps than inference's (a cost trade-off), not more")
    unlabelled = [s.name for s in cfg.data.sources if not s.has_affordance]
    if unlabelled and cfg.schedule.stage == "stage2" and cfg.schedule.stage2_predicted_fraction == 0:
        raise ConfigError(f"schedule.stage2_predicted_fraction is 0 (no predicted-World exposure) but data sources "
                          f"{', '.join(unlabelled)} have has_affordance: false, whose afd/heat inputs would come "
                          "from a predicted World; this ablation needs labelled robot data")
    if cfg.schedule.calibration_steps and not cfg.model.streams.afd:
        raise ConfigError("schedule.calibration_steps calibrates the afd codec, which this model does not have "
                          "(model.streams.afd is false); set it to 0")
    if cfg.run.init_from and cfg.dist.backend != "fsdp2":
        raise ConfigError("run.init_from is implemented for dist.backend=fsdp2 (export a DeepSpeed run with "
                          "tools/export.py and start the next stage with FSDP2)")
    if cfg.run.init_from and cfg.run.wan_weights:
        raise ConfigError("run.init_from and run.wan_weights both initialise the model; give one")
    if cfg.dist.backend == "deepspeed" and cfg.checkpoint.async_save:
        raise ConfigError("checkpoint.async_save works with dist.backend=fsdp2 only (DeepSpeed saves synchronously)")
    if len(cfg.optim.betas) != 2:
        raise ConfigError("config key 'optim.betas' must have two entries")
    m = cfg.model
    if m.loss.action_samples < 1:
        raise ConfigError("model.loss.action_samples must be >= 1 (action draws per robot clip)")
    if m.codec.latent_scale is not None and not (m.codec.latent_scale > 0 and m.codec.centre_and_scale):
        raise ConfigError("model.codec.latent_scale overrides the measured scale: it must be > 0, with "
                          "model.codec.centre_and_scale true (null: the measured scale)")
    if m.world.dim % m.world.num_heads:
        raise ConfigError("model.world.dim must be divisible by model.world.num_heads")
    if len(m.patch_size) != 3:
        raise ConfigError("model.patch_size must have three entries (t, h, w)")
    if m.latent_height % m.patch_size[1] or m.latent_width % m.patch_size[2] or m.patch_size[0] != 1:
        raise ConfigError("model.latent_height/width must be divisible by model.patch_size[1:]; patch_size[0] must be 1")
    stride_h, stride_w = m.image_height / m.latent_height, m.image_width / m.latent_width
    if m.streams.afd and (stride_h != stride_w or stride_h != 2 ** len(m.codec.channels)):
        raise ConfigError(
            f"model.codec.channels has {len(m.codec.channels)} stride-2 stages but image/latent size ratio is "
            f"{stride_h} x {stride_w}; it must be 2 ** len(channels) in both directions"
        )
    if m.streams.heat_to_action and not m.streams.heat:
        raise ConfigError("model.streams.heat_to_action needs model.streams.heat (there are no heat tokens to read)")
    if m.action.enabled:
        if m.action.num_layers != m.world.num_layers and not m.streams.late_fusion:
            raise ConfigError(
                "model.action.num_layers must equal model.world.num_layers (Action block i reads World block i) "
                "unless model.streams.late_fusion is on"
            )
        if m.action.dim % m.action.cross_head_dim:
            raise ConfigError("model.action.dim must be divisible by model.action.cross_head_dim")
    if m.history_frames + m.action.chunk > (m.history_slots + m.future_slots - 1) * m.frames_per_slot + 1:
        raise ConfigError("model.history_frames + model.action.chunk exceeds the frames covered by the latent slots")


def _check_schedule(cfg: ScheduleConfig) -> None:
    """Raise ValueError naming the key for values the types cannot rule out."""
    if cfg.stage not in STAGES:
        raise ValueError(f"schedule.stage is {cfg.stage!r}; valid values: {', '.join(STAGES)}")
    for name in ("calibration_steps", "world_warmup_steps"):
        if getattr(cfg, name) < 0:
            raise ValueError(f"schedule.{name} must be >= 0")
    if cfg.predicted_world_steps < 0:
        raise ValueError("schedule.predicted_world_steps must be >= 0 (0: sampler.world_steps)")
    for name in ("p_joint", "p_sync", "p_predicted_world"):
        ramp = getattr(cfg, name)
        if not (0 <= ramp.start <= 1 and 0 <= ramp.end <= 1):
            raise ValueError(f"schedule.{name}.start and .end are probabilities and must lie in [0, 1]")
    for name in ("lambda_action", "p_joint", "p_sync", "p_predicted_world"):
        ramp = getattr(cfg, name)
        if ramp.steps < 0 or ramp.delay < 0:
            raise ValueError(f"schedule.{name}.steps and .delay must be >= 0")
    if not 0 <= cfg.stage2_predicted_fraction <= 1:
        raise ValueError("schedule.stage2_predicted_fraction must lie in [0, 1]")


def _resolve_freeze(cfg: Config) -> None:
    """``train.freeze`` names top-level modules of the model this config builds: ``world``, ``action`` (with
    model.action.enabled) and ``codec`` (with model.streams.afd). Any other name, or one of a module the
    config switches off, fails here, at load, before a process starts. ``world`` means the World with its
    afd codec (the codec encodes the World's afd targets and decodes its predictions, so a frozen World
    needs a frozen codec): it adds ``codec`` where the model has one. Stage II's ``[world]`` thus holds over
    the full model and over configs/ablations/no_affordance.yaml (no codec) alike."""
    modules = {"world": True, "action": cfg.model.action.enabled, "codec": cfg.model.streams.afd}
    switches = {"action": "model.action.enabled", "codec": "model.streams.afd"}
    for name in cfg.train.freeze:
        if name not in modules:
            raise ConfigError(f"train.freeze names '{name}', which is not a module of the model; top-level modules: "
                              f"{', '.join(n for n, present in modules.items() if present)}")
        if not modules[name]:
            hint = " ('world' covers the codec where there is one: write [world])" if name == "codec" else ""
            raise ConfigError(f"train.freeze names '{name}', but {switches[name]} is false, so the model has no "
                              f"{name}{hint}")
    freeze = list(dict.fromkeys(cfg.train.freeze))
    if "world" in freeze and modules["codec"] and "codec" not in freeze:
        freeze.append("codec")
    cfg.train.freeze = freeze


VAL_TERMS = ("loss_rgb", "loss_afd", "loss_heat", "loss_rec", "loss_action")  # scored by train/validation.py
VAL_PARTS = ("fixed", "holdout", "all")  # data/validation_set.py's parts, and both together


def _check_best_metric(cfg: Config) -> None:
    """A validation metric must be one the run can report: val/<part>/<source or kind>/<term>."""
    metric = cfg.checkpoint.best_metric
    if not metric.startswith("val"):
        return
    names = {"fixed": [s.name for s in cfg.data.validation], "holdout": [s.name for s in cfg.data.sources],
             "all": []}
    parts = metric.split("/")
    ok = len(parts) == 4 and parts[0] == "val" and parts[1] in VAL_PARTS and parts[3] in VAL_TERMS and (
        parts[2] in ("human", "robot", *names[parts[1]]))
    if not ok:
        raise ConfigError(f"checkpoint.best_metric is {metric!r}; a validation metric is val/<part>/<name>/<term> "
                          f"with part one of {', '.join(VAL_PARTS)}, name a kind (human, robot) or, for fixed and "
                          f"holdout, one of that part's sources, and term one of {', '.join(VAL_TERMS)} "
                          f"(the paper's: val/all/robot/loss_action)")


def _validate_sources(data: DataConfig) -> None:
    for i, source in enumerate(data.sources):
        if source.kind not in ("human", "robot"):
            raise ConfigError(f"data.sources[{i}] ({source.name}): kind is {source.kind!r}; valid values: human, robot")
        if source.weight <= 0:
            raise ConfigError(f"data.sources[{i}] ({source.name}): weight must be positive")
        if source.name in ("human", "robot", "all") or "/" in source.name:
            raise ConfigError(f"data.sources[{i}]: the name {source.name!r} would be read as a validation metric's "
                              f"kind or part (val/<part>/<source>/<term>); choose another")
        if set(source.layout) - {"state", "action"} or (source.layout and source.kind != "robot"):
            raise ConfigError(f"data.sources[{i}] ({source.name}): layout takes the keys state and action (a robot "
                              f"source's layouts, docs/data.md#robot-layouts), got {sorted(source.layout)}")
        if not source.has_affordance and not (source.kind == "robot" and data.affordance_optional):
            raise ConfigError(f"data.sources[{i}] ({source.name}): has_affordance: false is for robot sources "
                              "read with data.affordance_optional: true (Stage II)")
    if not 0 < data.human_subset <= 1:
        raise ConfigError("config key 'data.human_subset' must lie in (0, 1] (no human data: data.robot_fraction=1.0)")
    if data.num_workers < 0 or data.max_bad_in_a_row < 1 or data.shuffle_buffer < 1:
        raise ConfigError("data.num_workers must be >= 0, data.max_bad_in_a_row and data.shuffle_buffer >= 1")
    if data.source == "shards":
        kinds = {s.kind for s in data.sources}
        if data.robot_fraction > 0 and "robot" not in kinds:
            raise ConfigError("data.robot_fraction > 0 but data.sources has no robot source")
        if data.robot_fraction < 1 and "human" not in kinds:
            raise ConfigError("data.robot_fraction < 1 but data.sources has no human source "
                              "(set data.robot_fraction=1.0 to train on robot data only)")


def to_yaml(cfg: Config) -> str:
    """The resolved configuration as YAML (written beside checkpoints and exports)."""
    return OmegaConf.to_yaml(OmegaConf.structured(cfg))
