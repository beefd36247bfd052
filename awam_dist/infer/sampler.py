"""The paper's inference (docs/design.md#inference): joint World + Action generation, then Action refinement on a cached World.

1. **Joint generation.** The future RGB, afd and heat latents and the action chunk start from
   independent Gaussian noise. Each model evaluation is one joint forward: the World blocks
   expose their RGB+afd keys/values and the Action blocks read them in the same pass (Masked
   Joint Self-Attention). The World and the Action follow the Euler schedules of
   :func:`joint_schedules`. By default (``timesteps: shared``) the Action follows the World's
   grid, ``world_steps`` steps at ``world_shift``, so tau_A = tau_W at every step: the
   synchronised timesteps that Stage I trains toward (``p_sync``), where the joint path saw
   its training. ``timesteps: separate`` gives the Action its own ``action_steps`` at
   ``action_shift``; when the counts differ, the expert with fewer steps is held at tau = 0
   for the remaining evaluations (its updates are then zero). The World's trajectory does not
   depend on the action (World tokens never attend to action tokens), so the completed World
   is exactly :meth:`AffordanceWAM.predict_world` of the same noise and World schedule, the
   function that makes training's predicted Worlds. The clean history is an input of every World
   forward, never a state of the integrator, so it is re-imposed after every World update by
   construction and comes back unchanged.
2. **Refinement.** The completed predicted World is held fixed: its per-layer RGB+afd
   keys/values at tau = 0 are computed **once** (:func:`world_cache`) and reused by every
   refinement step, since the Action Expert never changes them. The chunk is re-noised to
   tau = ``refine_strength`` (0.25) with fresh noise and integrated to 0 in ``refine_steps``
   (8) Action-only steps at ``action_shift``; the first step is evaluated at ``refine_strength``
   itself for every shift (:func:`flow.euler_schedule`), the time of the state it gets.
   ``cache=False`` recomputes the World every step (the reference the tests compare against).
3. **Independent pipeline** (ablation ``model.streams.independent_pipeline``): the World is
   completed alone first (World-only integration), then the action is generated from noise
   (``action_steps`` at ``action_shift``: there is no World time to follow) and refined on
   the same cache.

**Text.** The text embeddings of both experts and the cross-attention keys/values of every block
depend on the instruction alone: :meth:`AffordanceWAM.encode_text` computes them once per chunk and
every joint, World-only and refinement step reuses them (``reuse_text=False`` recomputes them per
evaluation, the reference; the results are identical). A :class:`TextCache` passed as ``text_cache``
keeps them across chunks for the same instruction (the policy keeps one). Everything runs under
``torch.inference_mode``.

The chunk's starting and re-noising draws are scaled by ``action_noise`` (1, the prior the Action Expert
trained on; 0 follows the flow from the noise's mean, a deterministic chunk).

Everything random comes from one ``torch.Generator``, so a seed gives the same actions. The
model runs in the dtype of its parameters (BF16 on a GPU, fp32 on the CPU); latents and the
integrator state stay fp32. Actions come out normalised; :class:`ActionScale` maps them back
to the data set's units.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, fields

import torch
from torch.utils._pytree import tree_flatten, tree_map, tree_unflatten

from awam_dist.config import TIMESTEPS, SamplerConfig
from awam_dist.model import flow
from awam_dist.model.awam import KV, AffordanceWAM, EncodedText


def add_sampler_arguments(parser) -> None:
    """The sampler options of the tools that sample, serve or export; an option not given keeps the run's (or the
    bundle's) ``sampler`` setting (:func:`sampler_overrides`)."""
    defaults = SamplerConfig()
    for name in ("world_steps", "action_steps", "refine_steps"):
        parser.add_argument(f"--{name.replace('_', '-')}", type=int, help=f"default: the run's (SamplerConfig: "
                            f"{getattr(defaults, name)})")
    for name in ("world_shift", "action_shift", "refine_strength", "action_noise"):
        parser.add_argument(f"--{name.replace('_', '-')}", type=float, help=f"default: the run's (SamplerConfig: "
                            f"{getattr(defaults, name)})")
    parser.add_argument("--timesteps", choices=TIMESTEPS, help="shared: the Action follows the World's grid "
                        "(tau_A = tau_W); separate: its own schedule (default: the run's)")


def sampler_overrides(args) -> dict:
    """The sampler options given on the command line (see :func:`add_sampler_arguments`)."""
    return {f.name: getattr(args, f.name) for f in fields(SamplerConfig) if getattr(args, f.name, None) is not None}


@dataclass
class Generation:
    """One inference call's outputs (batch first): latents fp32, fields in [0, 1], actions normalised."""

    rgb: torch.Tensor  # [B, C, history + future slots, h, w]: the given history, then the predicted future
    world: dict[str, torch.Tensor]  # the completed future streams: rgb, afd, heat (as the model has them)
    fields: torch.Tensor | None  # [B, T, H, W] the afd latents decoded by the codec
    action: torch.Tensor  # [B, T_A, d_A] after refinement
    action_before_refinement: torch.Tensor


class ActionScale:
    """Normalised actions back to a data set's units: ``a * std + mean``, the (mean, std) that
    :meth:`awam_dist.data.stats.Normalizer.moments` gives (what normalised them on load)."""

    def __init__(self, mean, std):
        self.mean = torch.as_tensor(mean, dtype=torch.float32)
        self.std = torch.as_tensor(std, dtype=torch.float32)

    def __call__(self, action: torch.Tensor) -> torch.Tensor:
        return action.float() * self.std.to(action.device) + self.mean.to(action.device)


def _version(tensor: torch.Tensor | None) -> int | None:
    """A tensor's in-place version counter (None for an inference tensor, which has none, and for None)."""
    return None if tensor is None or tensor.is_inference() else tensor._version


class TextCache:
    """The :class:`EncodedText` of the last few instructions, so chunks for the same instruction skip the text work.

    An entry is found by the text tensor's identity (the same tensor object, unmodified: its ``_version``;
    the policy hands the same tensor for the same instruction string; an inference tensor has no version
    counter and is taken as unmodified), else by content (equal shape,
    dtype, device and values: one comparison, read once per chunk). Entries belong to one model and to
    its current weights: any in-place change of a parameter (an optimiser step, a load) bumps its
    version and the entry is not used. ``size`` entries at most, least recently used dropped first.
    """

    def __init__(self, size: int = 4):
        self.size, self.entries = size, OrderedDict()
        self.hits = self.misses = 0

    @staticmethod
    def _weights(model: AffordanceWAM) -> tuple:
        return id(model), sum(p._version for p in model.parameters())

    @staticmethod
    def _same(a: torch.Tensor | None, b: torch.Tensor | None) -> bool:
        if a is None or b is None:
            return a is b
        return a.shape == b.shape and a.dtype == b.dtype and a.device == b.device and bool(torch.equal(a, b))

    def get(self, model: AffordanceWAM, text: torch.Tensor, text_mask: torch.Tensor | None) -> EncodedText:
        weights = self._weights(model)
        identity = (id(text), _version(text), id(text_mask), _version(text_mask))
        for key, (ident, held_text, held_mask, held_weights, encoded) in self.entries.items():
            if held_weights != weights:
                continue
            if (ident == identity and held_text is text) or (self._same(held_text, text)
                                                              and self._same(held_mask, text_mask)):
                self.entries.move_to_end(key)
                self.hits += 1
                return encoded
        self.misses += 1
        encoded = model.encode_text(text, text_mask)
        key = object()
        self.entries[key] = (identity, text, text_mask, weights, encoded)
        while len(self.entries) > self.size:
            self.entries.popitem(last=False)
        return encoded


COMPILE_MODES = ("eager", "compiled", "cudagraph")


class GraphedStep:
    """One model call (a joint step or an Action-only step) captured as a CUDA graph at its first call and replayed
    after: the tensors of the arguments (World state, times, action, the text keys/values, the World cache) are
    copied into static copies, the graph replays the whole eager forward with one launch, and the outputs are
    cloned (the next replay overwrites them). A call with other shapes or another structure is captured anew
    (batch-1 inference has one of each). The call must not synchronise or make host tensors (tested on the
    CPU: tests/test_model.py, tests/test_host_syncs.py)."""

    def __init__(self, fn):
        self.fn, self.key, self.graph = fn, None, None

    def __call__(self, *args, **kwargs):
        flat, spec = tree_flatten((args, kwargs))
        key = (spec, tuple((t.shape, t.dtype, t.device) if isinstance(t, torch.Tensor) else t for t in flat))
        if key != self.key:
            self._capture(flat, spec)
            self.key = key
        for static, value in zip(self.static, flat):
            if isinstance(value, torch.Tensor):
                static.copy_(value)
        self.graph.replay()
        return tree_map(lambda t: t.clone() if isinstance(t, torch.Tensor) else t, self.out)

    def _capture(self, flat, spec) -> None:
        self.static = [t.clone() if isinstance(t, torch.Tensor) else t for t in flat]
        args, kwargs = tree_unflatten(self.static, spec)
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):  # warm-up outside the capture (lazy tables, cuBLAS workspaces)
            for _ in range(2):
                self.fn(*args, **kwargs)
        torch.cuda.current_stream().wait_stream(side)
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph):
            self.out = self.fn(*args, **kwargs)


def compile_steps(model: AffordanceWAM, mode: str) -> AffordanceWAM:
    """How :func:`generate` runs the model's steps, set in place: ``eager`` leaves the model as it is;
    ``compiled`` compiles every World and Action block's forward (``torch.compile``, fullgraph, static shapes:
    identical blocks share one graph, so compilation takes one World and one Action block); ``cudagraph``
    captures the joint step (``velocities``) and the Action-only step (``action_velocity``) as CUDA graphs
    (:class:`GraphedStep`, CUDA only). Returns the model."""
    if mode not in COMPILE_MODES:
        raise ValueError(f"mode must be one of {', '.join(COMPILE_MODES)}, got {mode!r}")
    if mode == "compiled":
        for block in [*model.world.blocks, *(model.action.blocks if model.action is not None else [])]:
            block.forward = torch.compile(block.forward, fullgraph=True, dynamic=False)
    elif mode == "cudagraph":
        if not torch.cuda.is_available() or next(model.parameters()).device.type != "cuda":
            raise ValueError("CUDA graphs need the model on a CUDA device")
        model.velocities = GraphedStep(model.velocities)
        model.action_velocity = GraphedStep(model.action_velocity)
    return model


def padded_schedule(steps: int, evaluations: int, shift: float, start: float = 1.0, device=None) -> torch.Tensor:
    """``evaluations + 1`` times: the Euler schedule of ``steps`` steps, then held at 0."""
    taus = flow.euler_schedule(steps, shift, start, device=device)
    return torch.cat([taus, taus.new_zeros(evaluations - steps)])


def joint_schedules(cfg: SamplerConfig, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """(tau_W, tau_A) of the joint phase, equally long: shared grid, or each expert's own, padded with zeros."""
    world = flow.euler_schedule(cfg.world_steps, cfg.world_shift, device=device)
    if cfg.timesteps == "shared":
        return world, world.clone()
    evaluations = max(cfg.world_steps, cfg.action_steps)
    return (padded_schedule(cfg.world_steps, evaluations, cfg.world_shift, device=device),
            padded_schedule(cfg.action_steps, evaluations, cfg.action_shift, device=device))


def world_cache(model: AffordanceWAM, world: dict, history, text, text_mask) -> KV:
    """Per Action block, the keys/values it reads from the completed ``world`` at tau = 0 (no autograd state)."""
    return model.world_features({k: v.to(history.dtype) for k, v in world.items()}, history, text, text_mask,
                                detach=True)


def _model_dtype(model: AffordanceWAM) -> torch.dtype:
    return next(model.world.parameters()).dtype


def _tau(value: torch.Tensor, batch: int) -> torch.Tensor:
    return value.expand(batch)


def integrate_action(model: AffordanceWAM, action: torch.Tensor, taus: torch.Tensor, state, text, text_mask,
                     reads: Callable[[], KV]) -> torch.Tensor:
    """Action-only Euler steps along ``taus`` on the World keys/values ``reads()`` gives at each step."""
    b, dtype = action.shape[0], _model_dtype(model)
    for tau, tau_next in zip(taus[:-1], taus[1:]):
        v = model.action_velocity(reads(), action.to(dtype), _tau(tau, b), state.to(dtype), text, text_mask)
        action = action + (tau_next - tau) * v.float()
    return action


def refine(model: AffordanceWAM, world: dict, history, text, text_mask, state, action: torch.Tensor,
           cfg: SamplerConfig, generator: torch.Generator, cache: bool = True, reads: KV | None = None
           ) -> torch.Tensor:
    """Re-noise ``action`` to tau = refine_strength and integrate it to 0 on the fixed ``world``.

    With ``cache`` the World's keys/values are computed once (or taken from ``reads``); without,
    every step recomputes them from ``world``.
    """
    if cfg.refine_steps == 0:
        return action
    noise = cfg.action_noise * torch.randn(action.shape, generator=generator, device=action.device)
    a = flow.interpolate(action, noise, torch.full((action.shape[0],), cfg.refine_strength, device=action.device))
    if cache and reads is None:
        reads = world_cache(model, world, history, text, text_mask)
    taus = flow.euler_schedule(cfg.refine_steps, cfg.action_shift, cfg.refine_strength, device=action.device)
    return integrate_action(model, a, taus, state, text, text_mask,
                            (lambda: reads) if cache else (lambda: world_cache(model, world, history, text, text_mask)))


@torch.inference_mode()
def generate(model: AffordanceWAM, history: torch.Tensor, text: torch.Tensor, text_mask: torch.Tensor | None,
             state: torch.Tensor, cfg: SamplerConfig, generator: torch.Generator, cache: bool = True,
             reuse_text: bool = True, text_cache: TextCache | None = None) -> Generation:
    """The paper's inference for a batch: history [B, C, history_slots, h, w] clean latents, text [B, L, text_dim]
    with text_mask [B, L] (or None), state [B, d_s] normalised. ``generator`` lives on the model's device.

    ``reuse_text`` computes the text embeddings and every block's text keys/values once for the chunk
    (else per evaluation); ``text_cache`` keeps them across calls (see the module docstring)."""
    cfg.check()
    if model.action is None:
        raise ValueError("this model has no Action Expert (model.action.enabled is false)")
    b, device, dtype = history.shape[0], history.device, _model_dtype(model)
    shapes = model.shapes()
    streams = model.world.streams
    world = {name: torch.randn(b, *shapes[name], generator=generator, device=device) for name in streams}
    action = cfg.action_noise * torch.randn(b, *shapes["action"], generator=generator, device=device)
    given = history
    history, state = history.to(dtype), state.to(dtype)
    text = text.to(dtype)  # the same tensor when already in the model's dtype (its identity finds the cache entry)
    if reuse_text:
        text = model.encode_text(text, text_mask) if text_cache is None else text_cache.get(model, text, text_mask)

    if model.cfg.streams.independent_pipeline:
        world = model.predict_world(history, text, text_mask, world, cfg.world_steps, cfg.world_shift)
        reads = world_cache(model, world, history, text, text_mask)
        action = integrate_action(model, action, flow.euler_schedule(cfg.action_steps, cfg.action_shift, device=device),
                                  state, text, text_mask, lambda: reads)
    else:
        reads = None
        tau_w, tau_a = joint_schedules(cfg, device)
        for i in range(len(tau_w) - 1):
            out = model.velocities({k: v.to(dtype) for k, v in world.items()}, _tau(tau_w[i], b), history, text,
                                   text_mask, action=action.to(dtype), tau_a=_tau(tau_a[i], b), state=state)
            world = {k: v + (tau_w[i + 1] - tau_w[i]) * out[k].float() for k, v in world.items()}
            action = action + (tau_a[i + 1] - tau_a[i]) * out["action"].float()

    refined = refine(model, world, history, text, text_mask, state, action, cfg, generator, cache, reads)
    fields = model.codec.decode(world["afd"].to(dtype)).float() if model.codec is not None else None
    rgb = torch.cat([given, world["rgb"].to(given.dtype)], dim=2)
    return Generation(rgb=rgb, world=world, fields=fields, action=refined, action_before_refinement=action)

