"""A trained policy on one device, without the training stack: observation frames + instruction + state -> actions.

:func:`load_policy` reads a policy bundle (``tools/export.py --bundle``, awam_dist/infer/bundle.py:
weights, config, statistics, sampler defaults and frozen encoders in one directory, nothing
read from the training machine), or, on the training machine, a DCP checkpoint (a checkpoint
directory, or a run directory's newest complete one; read in one process, no process group) or
an exported ``.safetensors`` file, each with the resolved config saved beside it
(``config.yaml`` in the checkpoint, ``FILE.yaml`` beside the export). Those also need the
frozen encoders the training data was built with (``encoders/`` with ``vae/``,
``text_encoder/``, ``tokenizer/``: ``log.encoders``, or found beside the config's data shards,
or given) and the data sets' normalisation statistics (``data.stats``, or given). Statistics
covering several data sets need ``dataset`` (the name whose units the actions come out in).

:meth:`Policy.act` encodes the ``history_frames`` observed frames with the video VAE (causal in
time, so 5 frames give exactly the 2 history latent slots that the training clips' first 5
frames gave), the instruction with the text encoder (once per instruction string: its features and the
model's text keys/values are kept for later calls), normalises the state, runs
:func:`awam_dist.infer.sampler.generate` and returns the de-normalised chunk. Where the statistics of the served data
set carry its layout (data/layout.py: a source whose vectors the builder selected or converted), the state comes in
and the actions go out in that robot's own layout (an action trained relative to the state, a ``delta`` layout,
comes back absolute: the state the robot sent is added), and the padded state dimensions are zero, as in training. The
model runs in BF16 on a GPU and fp32 on the CPU, and so do the frozen encoders.
"""

from __future__ import annotations

import json
import logging
from collections import OrderedDict
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

from awam_dist.config import Config, load_config
from awam_dist.data.encoders import RANDOM_MARK, FrozenEncoders, find_encoders
from awam_dist.data.layout import RobotLayout
from awam_dist.data.shard_format import iter_shard
from awam_dist.data.specs import DataSourceError, SourceSpec
from awam_dist.data.stats import Normalizer, StatsError, load_stats
from awam_dist.distributed.checkpoint import CONFIG, consolidated_model_state, model_checkpoint
from awam_dist.distributed.verify import read_meta, refuse_damaged_export
from awam_dist.infer.bundle import Bundle, is_bundle
from awam_dist.infer.sampler import ActionScale, Generation, SamplerConfig, TextCache, generate
from awam_dist.model.awam import AffordanceWAM

log = logging.getLogger(__name__)
TEXTS_KEPT = 8  # instructions whose features and text keys/values a policy keeps


def checkpoint_config(path: str | Path) -> Config:
    """The resolved config saved with a checkpoint directory, a run directory's newest checkpoint or an export."""
    path = Path(path)
    if path.suffix == ".safetensors":
        config = path.with_suffix(".yaml")
        if not path.is_file() or not config.is_file():
            raise ValueError(f"{path} and its config {config} must both exist (tools/export.py writes them)")
        return load_config(config)
    checkpoint = model_checkpoint(path, verify=False)  # read_checkpoint verifies what it loads
    if not (checkpoint / CONFIG).is_file():
        raise ValueError(f"{checkpoint} has no {CONFIG}")
    return load_config(checkpoint / CONFIG)


def read_checkpoint(path: str | Path) -> tuple[Config, dict[str, torch.Tensor]]:
    """(config, model parameters) of a checkpoint directory, a run directory or an exported .safetensors file."""
    cfg, path = checkpoint_config(path), Path(path)
    if path.suffix == ".safetensors":
        refuse_damaged_export(path)
        return cfg, load_file(str(path))
    return cfg, consolidated_model_state(model_checkpoint(path))


def encoders_of(cfg: Config) -> Path | None:
    """``log.encoders``, else an ``encoders/`` directory beside or above the config's validation or training shards."""
    if cfg.log.encoders:
        return Path(cfg.log.encoders)
    for entry in [*cfg.data.validation, *cfg.data.sources]:
        try:
            shards = SourceSpec.parse(entry).expand()[:1]
        except DataSourceError:  # this machine lacks that source's shards
            continue
        for shard in shards:
            found = find_encoders(Path(shard).parent)
            if found is not None:
                return found
    return None


def control_rates(cfg: Config) -> dict[str, float]:
    """``{data set: frames per second}`` from the first sample of each robot source's shards that can be read."""
    rates: dict[str, float] = {}
    for entry in cfg.data.sources:
        spec = SourceSpec.parse(entry)
        if spec.kind != "robot":
            continue
        try:
            shard = spec.expand()[0]
            _, _, members, _ = next(iter_shard(shard))
            meta = json.loads(members["meta.json"])
            rates.setdefault(str(meta["dataset"]), float(meta["fps"]))
        except Exception as exc:  # noqa: BLE001 - a rate is a description; its absence is reported as None
            log.debug("no control rate from data source %s: %s", spec.name, exc)
    return rates


class Policy:
    """A model with its encoders and statistics; :meth:`act` is one inference call for one observation.

    ``info`` describes where the weights come from (source, step, ...) for :meth:`metadata`;
    ``control_hz`` the data sets' frame rates (one action per frame).
    """

    def __init__(self, model: AffordanceWAM, cfg: Config, encoders: FrozenEncoders, stats: dict,
                 dataset: str | None = None, sampler: SamplerConfig | None = None, info: dict | None = None,
                 control_hz: dict[str, float] | None = None):
        self.model, self.cfg, self.encoders = model.eval(), cfg, encoders
        self.sampler = sampler or cfg.sampler  # the run's schedules (its predicted Worlds were made with them)
        self.device = next(model.parameters()).device
        self.datasets = sorted(stats)
        if dataset is None and len(self.datasets) == 1:
            dataset = self.datasets[0]
        try:
            moments = Normalizer(stats, cfg.model).moments(dataset)
        except StatsError as exc:
            raise StatsError(f"{exc}; choose the data set whose units the actions come out in with dataset= "
                             "(serve_policy.py --dataset NAME)") from None
        self.dataset = dataset
        self.action_scale = ActionScale(*moments["action"])
        self.state_mean, self.state_std = moments["state"]
        entry = stats.get(dataset, {}).get("layout") if dataset is not None else None
        self.layout = RobotLayout.from_json(entry) if entry else None  # the robot's own vectors (data/layout.py)
        self.info = dict(info or {})
        self.control_hz = (control_hz or {}).get(dataset)
        # The instruction's umT5 features on the device in the model's dtype, one tensor per string (the same
        # object every call, so the sampler's TextCache finds its text keys/values by identity).
        self.texts: OrderedDict[str, torch.Tensor] = OrderedDict()
        self.text_cache = TextCache(size=TEXTS_KEPT)

    def instruction(self, instruction: str) -> torch.Tensor:
        """[1, L, text_dim] features of ``instruction``: encoded by the text encoder once, then reused."""
        if instruction in self.texts:
            self.texts.move_to_end(instruction)
        else:
            features = torch.from_numpy(self.encoders.encode_text(instruction).astype(np.float32))[None]
            self.texts[instruction] = features.to(self.device, next(self.model.parameters()).dtype)
            while len(self.texts) > TEXTS_KEPT:
                self.texts.popitem(last=False)
        return self.texts[instruction]

    def metadata(self) -> dict:
        """What a server sends each client on connect (openpi's metadata frame): shapes, rates, settings, origin."""
        m = self.cfg.model
        return {
            "policy": "AffordanceWAM",
            "frames_shape": [m.history_frames, m.image_height, m.image_width, 3],
            "state_dim": self.state_dim,
            "action_shape": [m.action.chunk, self.action_dim],
            "layout": None if self.layout is None else {"state": self.layout.state.describe(),
                                                        "action": self.layout.action.describe()},
            "control_hz": self.control_hz,
            "request": {"frames": "uint8 [P, H, W, 3], the last P observed frames, oldest first",
                        "state": "float32 [state_dim], in the data set's units",
                        "prompt": "str, the instruction (alias: instruction)", "seed": "int, optional (default 0)"},
            "reply": {"actions": "float32 action_shape, in the data set's units"},
            "dataset": self.dataset,
            "datasets": self.datasets,
            "sampler": asdict(self.sampler),
            "model": {**self.info, "parameters": sum(p.numel() for p in self.model.parameters()),
                      "dtype": str(next(self.model.parameters()).dtype).removeprefix("torch."),
                      "device": str(self.device)},
        }

    @property
    def state_dim(self) -> int:
        """The state the robot sends: its own layout's width (the data set's layout), else the model's."""
        return self.layout.state.source_dim if self.layout else self.cfg.model.action.state_dim

    @property
    def action_dim(self) -> int:
        """The action the robot gets back: its own layout's width, else the model's."""
        return self.layout.action.source_dim if self.layout else self.cfg.model.action.action_dim

    def check(self, frames: np.ndarray, state: np.ndarray) -> None:
        m = self.cfg.model
        want = (m.history_frames, m.image_height, m.image_width, 3)
        if not isinstance(frames, np.ndarray) or frames.dtype != np.uint8 or frames.shape != want:
            got = f"{frames.dtype} {list(frames.shape)}" if isinstance(frames, np.ndarray) else type(frames).__name__
            raise ValueError(f"frames must be uint8 {list(want)} (the last {m.history_frames} observed frames, "
                             f"oldest first), got {got}")
        if not isinstance(state, np.ndarray) or state.shape != (self.state_dim,) or not np.isfinite(state).all():
            raise ValueError(f"state must be a finite float array of shape [{self.state_dim}]")

    @torch.inference_mode()
    def generate(self, frames: np.ndarray, instruction: str, state: np.ndarray, seed: int | None = None) -> Generation:
        """The whole :class:`Generation` (predicted World too) for one observation."""
        self.check(frames, state)
        if not isinstance(instruction, str) or not instruction:
            raise ValueError("instruction must be a non-empty string")
        history = torch.from_numpy(self.encoders.encode_video(frames[None]).astype(np.float32)).to(self.device)
        text = self.instruction(instruction)
        normalised = (torch.as_tensor(self.model_state(state)) - self.state_mean) / self.state_std
        if self.layout is not None:  # padded dimensions are zero at the input, as in training (data/stats.py)
            normalised = normalised * torch.tensor(self.layout.state.valid, dtype=torch.float32)
        generator = torch.Generator(self.device).manual_seed(int(seed) if seed is not None else 0)
        return generate(self.model, history, text, None, normalised[None].to(self.device), self.sampler, generator,
                        text_cache=self.text_cache)

    def model_state(self, state: np.ndarray) -> np.ndarray:
        """The robot's state in the model's layout, float32 (the data set's layout applied, if it has one)."""
        state = np.asarray(state, dtype=np.float32)
        return state if self.layout is None else self.layout.state.apply(state)

    def act(self, frames: np.ndarray, instruction: str, state: np.ndarray, seed: int | None = None) -> np.ndarray:
        """The de-normalised action chunk float32 [T_A, d_A] for frames uint8 [P, H, W, 3] and state [d_s], both
        vectors in the robot's own layout where the data set has one (:attr:`state_dim`, :attr:`action_dim`)."""
        out = self.generate(frames, instruction, state, seed)
        chunk = self.action_scale(out.action[0]).cpu().numpy().astype(np.float32)
        return chunk if self.layout is None else self.layout.action.invert(chunk, np.asarray(state, np.float32))


def load_policy(checkpoint: str | Path, encoders: str | Path | None = None, device: str = "cpu",
                stats: str | Path | None = None, dataset: str | None = None,
                sampler: SamplerConfig | None = None) -> Policy:
    """A :class:`Policy` from a bundle or checkpoint (see the module docstring); ``device`` 'cpu' (fp32) or 'cuda'
    (BF16). ``encoders``, ``stats`` and ``sampler`` replace what the bundle or the config names."""
    if is_bundle(checkpoint):
        return _bundle_policy(Bundle.open(checkpoint), encoders, device, stats, dataset, sampler)
    cfg, params = read_checkpoint(checkpoint)
    model = model_from_params(cfg, params, device)
    directory = Path(encoders) if encoders else encoders_of(cfg)
    if directory is None or not (directory / "tokenizer").is_dir():
        raise ValueError(f"no frozen encoders found for {checkpoint} (looked at {directory}); pass the encoders/ "
                         "directory the training data was built with")
    stats_files = [stats] if stats else list(cfg.data.stats)
    if not stats_files:
        raise ValueError("no normalisation statistics: the config has no data.stats; pass the stats.json file")
    log.info("policy from %s on %s, encoders %s", checkpoint, device, directory)
    info = {"source": str(checkpoint)}
    if Path(checkpoint).suffix != ".safetensors":
        info["step"] = read_meta(model_checkpoint(checkpoint, verify=False)).get("step")
    frozen = FrozenEncoders.from_pretrained(cfg.model, directory / "vae", directory / "text_encoder",
                                            directory / "tokenizer", device, encoder_dtype(device),
                                            random=(directory / RANDOM_MARK).exists())
    return Policy(model, cfg, frozen, load_stats(stats_files), dataset, sampler, info, control_rates(cfg))


def encoder_dtype(device: str | torch.device) -> torch.dtype:
    """The frozen encoders' dtype: BF16 on a GPU (as the model), fp32 on the CPU."""
    return torch.bfloat16 if torch.device(device).type == "cuda" else torch.float32


def model_from_params(cfg: Config, params: dict[str, torch.Tensor], device: str = "cpu") -> AffordanceWAM:
    """The model of ``cfg`` with ``params`` on ``device``: BF16 on a GPU, fp32 on the CPU (no encoders, no stats)."""
    model = AffordanceWAM(cfg.model)
    model.load_state_dict(params)
    dtype = torch.bfloat16 if torch.device(device).type == "cuda" else torch.float32
    return model.to(device=device, dtype=dtype)


def _bundle_policy(bundle: Bundle, encoders: str | Path | None, device: str, stats: str | Path | None,
                   dataset: str | None, sampler: SamplerConfig | None) -> Policy:
    """A policy from the bundle's files alone (encoders too large to copy: found under ``encoders``, checked)."""
    cfg = bundle.cfg
    model = model_from_params(cfg, bundle.weights(), device)
    paths = bundle.encoder_paths(encoders)
    frozen = FrozenEncoders.from_pretrained(cfg.model, paths["vae"], paths["text_encoder"], paths["tokenizer"], device,
                                            encoder_dtype(device), random=bundle.random_encoders)
    source = bundle.manifest["source"]
    info = {"bundle": str(bundle.root.resolve()), "source": source.get("checkpoint"), "step": source.get("step")}
    log.info("policy from bundle %s (step %s) on %s", bundle.root, info["step"], device)
    return Policy(model, cfg, frozen, load_stats(stats) if stats else bundle.stats(), dataset,
                  sampler or bundle.sampler(), info, bundle.manifest["control_hz"])
