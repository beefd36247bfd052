"""AffordanceWAM: the World Expert, the Action Expert and the affordance codec, and the objective.

Forward modes (docs/design.md#the-model):

- World-only (``velocities`` without ``action``): human batches; the Action Expert is not
  called at all.
- joint (``velocities`` with ``action``): robot batches; Action block i reads the RGB+afd
  keys/values of World block i computed on the same noisy World at tau_W.
- fixed-World (``action_velocity_fixed_world``): the World runs on a completed World (clean
  targets or a predicted World) at tau = 0; its keys/values, optionally detached, condition
  the action.
- predicted World (``predict_world``): the World Expert alone integrates the future streams
  from Gaussian noise to tau = 0, without gradient. It is the one function that makes a
  predicted World, and its default schedule is inference's (``SamplerConfig``: 35 steps at
  shift 5): inference's joint generation gives the same World from the same noise (World
  tokens never read action tokens), so the Worlds that train refinement are the Worlds
  refinement gets. Fewer steps are a cost option of the caller (``schedule.predicted_world_steps``).

Objectives (``forward(batch, objective=...)``, so that FSDP2's hooks wrap every call):
``flow`` (:meth:`loss`, Stage I), ``calibration`` (:meth:`calibration_loss`, the codec
alone), ``adaptation`` (:meth:`adaptation_loss`, Stage II: the World frozen and run
without autograd state, the Action Expert trained on its detached features) and
``predict`` (:meth:`predicted_world`, for previews).

``loss.action_samples`` = R draws (tau_A, chunk noise) per robot clip in every objective: the World runs
once per clip and the Action Expert once per draw on that clip's keys/values (the Action Expert is a few
percent of a step's FLOPs, so R = 4 costs little; on the policy benchmark it did not help, docs/model.md).

Ablations are config switches (``model.streams``): no afd / no heat remove streams (heat
without afd: heat reads RGB + heat, action reads RGB); ``heat_to_action`` lets action read heat
keys; ``late_fusion`` makes the last Action block the only World-to-Action fusion (it reads the
last World layer; the other Action blocks read no World), with the full model's parameters and
tokens; ``independent_pipeline`` makes the action read a completed, detached World only, in
Stage I and Stage II (the World is never shaped by the action loss, and the action never sees
a noisy World).
"""

from __future__ import annotations

import time
from typing import NamedTuple

import torch
from torch import nn

from awam_dist.config import ModelConfig, SamplerConfig
from awam_dist.seeding import stable_seed
from awam_dist.shapes import sample_shapes
from awam_dist.model import flow
from awam_dist.model.action import ActionExpert
from awam_dist.model.codec import AffordanceCodec
from awam_dist.model.wan import TextCondition
from awam_dist.model.world import WorldExpert

KV = list[tuple[torch.Tensor, torch.Tensor]]


class EncodedText(NamedTuple):
    """Text features as both experts read them (:meth:`AffordanceWAM.encode_text`): each expert's text embedding
    and every block's cross-attention keys/values, computed once and passed wherever ``text`` goes (the
    mask travels with it). Inference computes it once per instruction; it holds no autograd state."""

    world: TextCondition
    action: TextCondition | None


def split_text(text) -> tuple:
    """(World text, Action text): the two parts of an :class:`EncodedText`, or raw features twice."""
    return (text.world, text.action) if isinstance(text, EncodedText) else (text, text)


def repeat_samples(x, r: int):
    """Every sample of ``x`` ``r`` times in a row (sample b at rows b * r .. b * r + r - 1): a tensor, or a list or
    (named) tuple of them such as per-block keys/values or a :class:`TextCondition`; None stays None."""
    if x is None or r == 1:
        return x
    if isinstance(x, torch.Tensor):
        return x.repeat_interleave(r, 0)
    items = [repeat_samples(v, r) for v in x]
    return type(x)(*items) if hasattr(x, "_fields") else type(x)(items)


class AffordanceWAM(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.world = WorldExpert(cfg)
        self.action = ActionExpert(cfg) if cfg.action.enabled else None
        self.codec = AffordanceCodec(cfg) if cfg.streams.afd else None
        if not torch.empty(0).is_meta:  # under `with torch.device("meta")` the engine initialises later
            self.init_weights()

    def init_weights(self, seed: int | None = None) -> None:
        """Fresh initialisation of every parameter (Wan's scheme); pretrained weights are loaded by weights.py.

        With ``seed``, each module's parameters come from a CPU generator seeded by (seed, module
        name), so the values do not depend on the order of initialisation or on how the model is
        split; the engine relies on this to initialise a sharded model one full-size module at a time.
        """
        for name, module in self.named_modules():
            if next(module.parameters(recurse=False), None) is not None:
                self.init_parameters(name, module, seed)

    def init_parameters(self, name: str, module: nn.Module, seed: int | None = None) -> None:
        """Initialise the own parameters of ``module``, found at ``name`` in this model (or a stand-in for it)."""
        part, _, inner = name.partition(".")
        with torch.random.fork_rng(devices=[]):
            if seed is not None:
                torch.manual_seed(stable_seed(seed, name))
            getattr(self, part).init_parameters(inner, module)

    # ----------------------------------------------------------------------------- forward
    def action_reads(self, world_kv: KV, detach: bool = False) -> KV:
        """Per Action block, the World keys/values it attends to (masking rule (c), ablations)."""
        s = self.cfg.streams
        n = self.world.layout.action_keys
        if s.late_fusion:  # one fusion point: the last Action block reads the last World layer, the others none
            world_kv = [None] * (len(self.action.blocks) - 1) + [world_kv[-1]]
        reads = [None if kv is None else (kv[0][:, :, :n], kv[1][:, :, :n]) for kv in world_kv]
        if detach or s.independent_pipeline:
            reads = [None if kv is None else (kv[0].detach(), kv[1].detach()) for kv in reads]
        return reads

    @torch.no_grad()
    def encode_text(self, text: torch.Tensor, text_mask: torch.Tensor | None = None, action: bool = True
                    ) -> EncodedText:
        """Text features [B, L, text_dim] (and mask [B, L]) as every block reads them, for reuse by every evaluation
        on the same text: :class:`EncodedText` (the Action Expert's part only with ``action`` and an Action Expert)."""
        return EncodedText(self.world.encode_text(text, text_mask),
                           self.action.encode_text(text, text_mask) if action and self.action is not None else None)

    def velocities(self, world, tau_w, history, text, text_mask=None, action=None, tau_a=None, state=None):
        """Velocities of the noisy World streams (future slots) and, given ``action``, of the chunk.

        ``text_mask`` [B, L] marks valid text tokens (each row needs at least one); None = all valid.
        ``text`` may be an :class:`EncodedText` of the same features (the same result, without recomputing them).
        ``action`` may hold several draws per clip (:meth:`action_velocity`); the World runs once per clip.
        """
        out, kv = self.world(world, tau_w, history, split_text(text)[0], text_mask, keep_kv=action is not None)
        if action is not None:
            if self.action is None:
                raise ValueError("this model has no Action Expert (model.action.enabled is false)")
            if tau_a is None or state is None:
                raise ValueError("the joint forward needs tau_a and state together with action")
            out["action"] = self.action_velocity(self.action_reads(kv), action, tau_a, state, text, text_mask)
        return out

    def world_features(self, world, history, text, text_mask=None, detach: bool = True) -> KV:
        """Per-block World keys/values of a completed World at tau = 0 (the fixed condition).

        With ``detach`` the World runs without autograd state. The result can be cached and
        reused for every Action-only step (inference refinement).
        """
        tau0 = torch.zeros(history.shape[0], device=history.device)
        return self.world_reads(world, tau0, history, text, text_mask, detach)

    def world_reads(self, world, tau_w, history, text, text_mask=None, detach: bool = True) -> KV:
        """What the Action blocks read from a World forward at per-sample times ``tau_w`` (no heads)."""
        with torch.set_grad_enabled(torch.is_grad_enabled() and not detach):
            _, kv = self.world(world, tau_w, history, split_text(text)[0], text_mask, heads=False)
        return self.action_reads(kv, detach=detach)

    def action_velocity(self, reads: KV, action, tau_a, state, text, text_mask=None) -> torch.Tensor:
        """Action velocity from World keys/values already selected by :meth:`action_reads`.

        ``action`` and ``tau_a`` may hold R draws per clip ([B * R, ...], clip b's at rows b * R ..
        b * R + R - 1; ``loss.action_samples`` in training): the keys/values, the state and the text, which belong
        to the B clips, are repeated to match, so the World that made them ran once per clip.
        """
        r, rest = divmod(action.shape[0], state.shape[0])
        if rest or not r:
            raise ValueError(f"the chunk batch ({action.shape[0]}) must be a multiple of the clips' ({state.shape[0]})")
        reads, state, text, text_mask = (repeat_samples(x, r) for x in (reads, state, split_text(text)[1], text_mask))
        return self.action(action, tau_a, state, reads, text, text_mask)

    def action_velocity_fixed_world(self, world, history, text, text_mask, action, tau_a, state,
                                    detach: bool = True) -> torch.Tensor:
        return self.action_velocity(self.world_features(world, history, text, text_mask, detach),
                                    action, tau_a, state, text, text_mask)

    @torch.no_grad()
    def predict_world(self, history, text, text_mask, prior: dict, steps: int = SamplerConfig.world_steps,
                      shift: float = SamplerConfig.world_shift) -> dict:
        """The model's own completed World: every future stream integrated from ``prior`` noise to tau = 0.

        prior: {stream: [B, ...] Gaussian noise} for every World stream; ``steps`` Euler steps of the
        World Expert (World-only, heads on) with the time ``shift``, by default inference's World
        schedule; no gradient. The text embedding and the blocks' text keys/values are computed once for all
        steps (``text`` may already be an :class:`EncodedText`).
        """
        streams = self.world.streams
        state = {name: prior[name].float() for name in streams}
        taus = flow.euler_schedule(steps, shift, device=history.device)
        world_text = split_text(text)[0]
        if not isinstance(world_text, TextCondition):
            world_text = self.world.encode_text(world_text, text_mask)
        for tau, tau_next in zip(taus[:-1], taus[1:]):
            velocity, _ = self.world(state, tau.expand(history.shape[0]), history, world_text, text_mask,
                                     keep_kv=False)
            state = {name: state[name] + (tau_next - tau) * velocity[name].float() for name in streams}
        return state

    def _timed_prediction(self, terms: dict, *args) -> dict:
        """:meth:`predict_world`, timed without a host sync, and its sample count in
        ``terms['predicted_world_samples']`` (for the FLOPs count). On CUDA the time is a pair of CUDA events
        kept for :meth:`take_prediction_events` (the trainer reads them with the step's metrics); elsewhere it
        goes to ``terms['predicted_world_s']`` (logged as its cost)."""
        if args[0].is_cuda:
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            world = self.predict_world(*args)
            end.record()
            self.__dict__.setdefault("prediction_events", []).append((start, end))
        else:
            start = time.perf_counter()
            world = self.predict_world(*args)
            terms["predicted_world_s"] = torch.tensor(time.perf_counter() - start, device=args[0].device)
        terms["predicted_world_samples"] = torch.tensor(args[0].shape[0])  # on the CPU: reading it never syncs
        return world

    def take_prediction_events(self) -> list:
        """The (start, end) CUDA events of the predicted Worlds made since the last call (none off CUDA)."""
        return self.__dict__.pop("prediction_events", [])

    # ----------------------------------------------------------------------------- objective
    def forward(self, batch: dict, objective: str = "flow", **kwargs) -> dict[str, torch.Tensor]:
        """``model(batch, objective=...)`` runs that objective inside the wrappers' forward hooks (FSDP2)."""
        objectives = {"flow": self.loss, "calibration": self.calibration_loss, "adaptation": self.adaptation_loss,
                      "predict": self.predicted_world}
        if objective not in objectives:
            raise ValueError(f"objective must be one of {', '.join(objectives)}, got {objective!r}")
        return objectives[objective](batch, **kwargs)

    @torch.no_grad()
    def predicted_world(self, batch: dict, noise: dict, steps: int = SamplerConfig.world_steps,
                        shift: float = SamplerConfig.world_shift) -> dict[str, torch.Tensor]:
        """The predicted World of a batch's clips from the draws' ``prior_*`` noise, plus its afd decoded to
        ``fields`` [B, T, H, W] by the codec (for previews; no gradient)."""
        history = batch["rgb"][:, :, : self.cfg.history_slots]
        prior = {k: noise[f"prior_{k}"] for k in self.world.streams}
        world = self.predict_world(history, batch["text"], batch.get("text_mask"), prior, steps, shift)
        if self.codec is not None:
            world["fields"] = self.codec.decode(world["afd"]).float().clamp(0, 1)
        return world

    def calibration_loss(self, batch: dict, noise: dict | None = None) -> dict[str, torch.Tensor]:
        """Codec calibration (the first Stage I phase): reconstruction of the afd fields only; no expert runs.
        'rec_zero' is the MSE of an all-zero reconstruction (what a codec that has not learned the peaks scores), for
        the trainer's check that calibration ended with a codec that reconstructs them; 'afd_latent_rms' is the RMS
        of the latent's deviation from the empty field's code, which the trainer stores as the codec's measured
        scale at the last calibration update (model/codec.py)."""
        if self.codec is None:
            raise ValueError("codec calibration needs the afd stream (model.streams.afd); set "
                             "schedule.calibration_steps: 0 for a model without it")
        _, rec, structure = self.codec(batch["afd"], structure=True, weight=self.weights(batch)[1])
        return {"loss": rec, "loss_rec": rec, "rec_zero": batch["afd"].float().square().mean(),
                "afd_latent_rms": structure}

    def draw_noise(self, batch_size: int, generator: torch.Generator | None = None, device=None) -> dict:
        """Every random draw of one :meth:`loss` call: 'tau_w', 'tau_a' [B] and Gaussian noise per World stream
        (future slots) and for the action chunk. The trainer draws them per sample, so that a run's randomness
        depends on the sample, not on how the global batch is split over ranks."""
        shift, shapes = self.cfg.loss.tau_shift, self.shapes()
        draws = {"tau_w": flow.sample_tau(batch_size, shift, generator, device),
                 "tau_a": flow.sample_tau(batch_size, shift, generator, device)}
        for name in self.world.streams + (["action"] if self.action is not None else []):
            draws[name] = torch.randn(batch_size, *shapes[name], generator=generator, device=device)
        for name in self.world.streams:  # the starting noise of a predicted World
            draws[f"prior_{name}"] = torch.randn(batch_size, *shapes[name], generator=generator, device=device)
        more = self.cfg.loss.action_samples - 1
        if self.action is not None and more:  # drawn last: the draws above do not depend on action_samples
            uniform = torch.rand(batch_size, more, generator=generator, device=device)
            draws["tau_a_more"] = flow.shift_tau(uniform, shift)
            draws["action_more"] = torch.randn(batch_size, more, *shapes["action"], generator=generator, device=device)
        return draws

    def action_draws(self, draws: dict, sync_with: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(tau_A [B * R], chunk noise [B * R, T_A, d_A]) of :meth:`draw_noise`'s draws for B clips, R =
        ``loss.action_samples`` per clip, clip b's at rows b * R .. b * R + R - 1; with ``sync_with`` (tau_W [B]),
        every draw of a clip takes its tau_W (the synchronised path)."""
        r = self.cfg.loss.action_samples
        tau, noise = draws["tau_a"], draws["action"]
        if r > 1:
            tau = torch.cat([tau[:, None], draws["tau_a_more"]], 1).flatten()
            noise = torch.cat([noise[:, None], draws["action_more"]], 1).flatten(0, 1)
        if sync_with is not None:
            tau = repeat_samples(sync_with, r)
        return tau, noise

    def action_mask(self, batch: dict) -> torch.Tensor | None:
        """[B * R, 1, d_A] of the batch's 'action_valid' (data/batches.py: 0 on the action dimensions a sample's
        layout pads, which then train nothing), repeated for the R action draws per clip; None: every dimension."""
        valid = batch.get("action_valid")
        return None if valid is None else repeat_samples(valid, self.cfg.loss.action_samples)[:, None, :]

    @staticmethod
    def weights(batch: dict) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """(every term's per-sample weight, the afd/heat/reconstruction terms' one) [B] of a batch, None: 1.
        'sample_weight' (validation's padding rows: 0) weighs every term; 'afd_weight' (data/batches.py: 0 for a
        clip without an annotated field) the affordance terms too."""
        sample = batch.get("sample_weight")
        return sample, flow.sample_weights(sample, batch.get("afd_weight"))

    def loss(self, batch: dict, generator: torch.Generator | None = None, action_path: str = "joint",
             sync_tau: bool = False, lambda_action: float | None = None, detach_fixed_world: bool = True,
             condition_world: dict | None = None, noise: dict | None = None, condition: str = "clean",
             predicted_world_steps: int = SamplerConfig.world_steps,
             predicted_world_shift: float = SamplerConfig.world_shift) -> dict[str, torch.Tensor]:
        """Flow-matching objective of one micro-batch; returns 'loss' and every term by name.

        batch: 'rgb' [B, C, history+future slots, h, w] clean latents; 'afd' fields
        [B, T, H, W] in [0, 1]; 'heat' [B, C, future slots, h, w]; 'text' [B, L, text_dim];
        optional 'text_mask' [B, L]; robot batches add 'action' [B, T_A, d_A] and 'state', optionally
        'action_valid' [B, d_A] (:meth:`action_mask`); optional per-sample weights 'sample_weight' and 'afd_weight'
        [B] (:meth:`weights`).
        ``action_path`` is 'joint' or 'fixed' (fixed-World: World at tau = 0 on
        ``condition_world``, default the clean targets, detached if ``detach_fixed_world``;
        ``condition='predicted'`` makes it the model's own :meth:`predict_world` of
        ``predicted_world_steps`` Euler steps at ``predicted_world_shift`` from the draws' ``prior_*`` noise).
        With the independent-pipeline ablation the action always takes the fixed path.
        ``noise`` holds the draws of :meth:`draw_noise`; without it they come from ``generator``,
        which must then live on the batch's device.
        """
        cfg, weights = self.cfg, self.cfg.loss
        rgb = batch["rgb"]
        b, device = rgb.shape[0], rgb.device
        history, clean = rgb[:, :, : cfg.history_slots], {"rgb": rgb[:, :, cfg.history_slots:]}
        terms: dict[str, torch.Tensor] = {}
        weight, afd_weight = self.weights(batch)
        if self.codec is not None:
            latent, terms["loss_rec"] = self.codec(batch["afd"], weight=afd_weight)
            clean["afd"] = latent.detach()
        if "heat" in self.world.streams:
            clean["heat"] = batch["heat"]

        draws = self.draw_noise(b, generator, device) if noise is None else noise
        tau_w = draws["tau_w"]
        noise = {k: draws[k].to(v.dtype) for k, v in clean.items()}
        noisy = {k: flow.interpolate(clean[k], noise[k], tau_w) for k in clean}
        text, text_mask = batch["text"], batch.get("text_mask")

        robot = "action" in batch and self.action is not None
        if robot and action_path not in ("joint", "fixed"):
            raise ValueError(f"action_path must be 'joint' or 'fixed', got {action_path!r}")
        joint = robot and action_path == "joint" and not cfg.streams.independent_pipeline
        if robot:
            tau_a, action_noise = self.action_draws(draws, tau_w if sync_tau else None)
            clean_action = repeat_samples(batch["action"], cfg.loss.action_samples)
            action_noise = action_noise.to(clean_action.dtype)
            noisy_action = flow.interpolate(clean_action, action_noise, tau_a)

        if joint:
            pred = self.velocities(noisy, tau_w, history, text, text_mask, noisy_action, tau_a, batch["state"])
        else:
            pred = self.velocities(noisy, tau_w, history, text, text_mask)
            if robot:
                if condition == "predicted":
                    prior = {k: draws[f"prior_{k}"] for k in self.world.streams}
                    condition_world = self._timed_prediction(terms, history, text, text_mask, prior,
                                                             predicted_world_steps, predicted_world_shift)
                elif condition != "clean":
                    raise ValueError(f"condition must be 'clean' or 'predicted', got {condition!r}")
                pred["action"] = self.action_velocity_fixed_world(
                    clean if condition_world is None else condition_world, history, text, text_mask,
                    noisy_action, tau_a, batch["state"], detach=detach_fixed_world or cfg.streams.independent_pipeline)

        total = torch.zeros((), device=device)
        for stream in self.world.streams:
            terms[f"loss_{stream}"] = flow.flow_loss(pred[stream], flow.velocity_target(clean[stream], noise[stream]),
                                                     weight if stream == "rgb" else afd_weight)
            total = total + getattr(weights, stream) * terms[f"loss_{stream}"]
        if "loss_rec" in terms:
            total = total + weights.rec * terms["loss_rec"]
        if robot:
            terms["loss_action"] = flow.flow_loss(pred["action"], flow.velocity_target(clean_action, action_noise),
                                                  repeat_samples(weight, cfg.loss.action_samples),
                                                  self.action_mask(batch))
            lam = weights.action if lambda_action is None else lambda_action
            total = total + lam * terms["loss_action"]
        return {"loss": total, **terms}

    def adaptation_loss(self, batch: dict, noise: dict, predicted_samples: int = 0,
                        predicted_world_steps: int = SamplerConfig.world_steps,
                        predicted_world_shift: float = SamplerConfig.world_shift,
                        lambda_action: float | None = None, fill_affordance: bool = False,
                        refinement: tuple[float, float] | None = None) -> dict[str, torch.Tensor]:
        """Stage II: the Action loss on a frozen World's detached features (robot batches only).

        The World (and codec) run without autograd state. The first ``B - predicted_samples``
        samples read the World's features at their own random noise level tau_W (the noisy clean
        World, as in the joint path; with the independent pipeline, the completed clean World at
        tau = 0, its fixed condition); the last ``predicted_samples`` read a completed predicted
        World at tau = 0. ``fill_affordance`` is for configs with robot sources without afd/heat
        labels (``has_affordance: false``), decided from the config so that every rank runs the same
        modules: a predicted World is made for every sample of every micro-batch, and a batch without
        'afd' or 'heat' takes those streams' clean values from it (the labels the frozen World would
        itself give). Without it and without predicted samples, no World prediction runs at all.

        ``refinement`` = (strength, shift) of inference's refinement trains the action times that inference
        evaluates instead of :meth:`draw_noise`'s independent tau_A: a noisy-World sample takes tau_A = tau_W
        (the joint phase runs the Action on the World's grid), a predicted-World sample a time of the
        refinement's range (0, strength] at its shift. The same uniform draws are mapped, so nothing else in
        the draws changes. With the independent pipeline the noisy-World samples keep their drawn tau_A (their
        World is completed, at tau = 0, and the Action's own schedule starts from noise).
        """
        cfg = self.cfg
        if self.action is None or "action" not in batch:
            raise ValueError("the adaptation objective needs the Action Expert and robot batches")
        rgb = batch["rgb"]
        b = rgb.shape[0]
        if not 0 <= predicted_samples <= b:
            raise ValueError(f"predicted_samples must lie in [0, {b}], got {predicted_samples}")
        history, text, text_mask = rgb[:, :, : cfg.history_slots], batch["text"], batch.get("text_mask")
        terms: dict[str, torch.Tensor] = {}
        labels = {"afd", "heat"} & set(self.world.streams)
        if not fill_affordance and (not labels <= set(batch) or any(f"has_{k}" in batch for k in labels)):
            raise ValueError("a robot batch without afd/heat labels needs fill_affordance (a data source with "
                             "has_affordance: false)")
        keep = b - predicted_samples
        first = 0 if fill_affordance else keep  # the predicted World covers samples first..b-1
        with torch.no_grad():
            if predicted_samples or fill_affordance:
                part = slice(first, None)
                prior = {k: noise[f"prior_{k}"][part] for k in self.world.streams}
                mask = None if text_mask is None else text_mask[part]
                predicted = self._timed_prediction(terms, history[part], text[part], mask, prior,
                                                   predicted_world_steps, predicted_world_shift)
            clean = self.recorded_world(batch)
            for name in labels:  # a sample without labels takes the predicted World's (fill_affordance)
                if clean[name] is None:
                    clean[name] = predicted[name]
                elif f"has_{name}" in batch:
                    has = batch[f"has_{name}"].view(-1, *[1] * (clean[name].dim() - 1))
                    clean[name] = torch.where(has, clean[name], predicted[name].to(clean[name].dtype))
            tau_w = torch.zeros_like(noise["tau_w"]) if cfg.streams.independent_pipeline else noise["tau_w"]
            world = {k: flow.interpolate(v, noise[k].to(v.dtype), tau_w) for k, v in clean.items()}
            if predicted_samples:
                world = {k: torch.cat([v[:keep], predicted[k][keep - first:].to(v.dtype)]) for k, v in world.items()}
                tau_w = torch.cat([tau_w[:keep], torch.zeros_like(tau_w[keep:])])
            reads = self.world_reads(world, tau_w, history, text, text_mask, detach=True)
        tau_a, action_noise = self.action_draws(noise)
        if refinement is not None:
            tau_a = self._inference_action_times(tau_a, noise["tau_w"], keep, *refinement)
        action = repeat_samples(batch["action"], cfg.loss.action_samples)
        action_noise = action_noise.to(action.dtype)
        pred = self.action_velocity(reads, flow.interpolate(action, action_noise, tau_a), tau_a, batch["state"], text,
                                    text_mask)
        terms["loss_action"] = flow.flow_loss(pred, flow.velocity_target(action, action_noise),
                                              mask=self.action_mask(batch))
        lam = cfg.loss.action if lambda_action is None else lambda_action
        return {"loss": lam * terms["loss_action"], **terms}

    def recorded_world(self, batch: dict) -> dict[str, torch.Tensor | None]:
        """The batch's recorded future as the World's clean streams: the future RGB latents, the codec's afd latents
        (encoder only) and the heat fields; None for a label the batch does not carry."""
        clean = {"rgb": batch["rgb"][:, :, self.cfg.history_slots:]}
        if self.codec is not None:
            clean["afd"] = self.codec(batch["afd"], reconstruct=False)[0] if "afd" in batch else None
        if "heat" in self.world.streams:
            clean["heat"] = batch.get("heat")
        return clean

    def _inference_action_times(self, tau_a: torch.Tensor, tau_w: torch.Tensor, keep: int, strength: float,
                                shift: float) -> torch.Tensor:
        """tau_A [B * R] of :meth:`adaptation_loss` with ``refinement``: clips ``keep``.. read a predicted World."""
        r, uniform = self.cfg.loss.action_samples, flow.unshift_tau(tau_a, self.cfg.loss.tau_shift)
        refining = flow.shift_tau(uniform * flow.unshift_tau(strength, shift), shift)
        joint = tau_a if self.cfg.streams.independent_pipeline else repeat_samples(tau_w, r)
        predicted = repeat_samples(torch.arange(tau_w.shape[0], device=tau_w.device) >= keep, r)
        return torch.where(predicted, refining, joint)

    # ----------------------------------------------------------------------------- examples
    def shapes(self) -> dict[str, tuple[int, ...]]:
        """Per-sample shapes of every model input (no batch dimension); see awam_dist/shapes.py."""
        return {k: v for k, v in sample_shapes(self.cfg).items() if k not in ("clip", "text")}

    def example_inputs(self, batch_size: int, generator: torch.Generator | None = None,
                       text_tokens: int = 16, device=None) -> dict:
        """Random keyword arguments for :meth:`velocities` (all enabled streams and the action)."""
        shapes = self.shapes()

        def randn(*shape):
            return torch.randn(batch_size, *shape, generator=generator).to(device)

        inputs = {
            "world": {s: randn(*shapes[s]) for s in self.world.streams},
            "tau_w": torch.rand(batch_size, generator=generator).to(device),
            "history": randn(*shapes["history"]),
            "text": randn(min(text_tokens, self.cfg.max_text_tokens), self.cfg.world.text_dim),
            "text_mask": torch.ones(batch_size, min(text_tokens, self.cfg.max_text_tokens), dtype=torch.bool,
                                    device=device),
        }
        if self.action is not None:
            inputs.update(action=randn(*shapes["action"]), state=randn(*shapes["state"]),
                          tau_a=torch.rand(batch_size, generator=generator).to(device))
        return inputs

    def example_batch(self, batch_size: int, robot: bool = True, generator: torch.Generator | None = None,
                      text_tokens: int = 16, device=None) -> dict:
        """A random clean batch for :meth:`loss`: a robot batch, or a human one without action/state."""
        inputs = self.example_inputs(batch_size, generator, text_tokens, device)
        batch = {
            "rgb": torch.cat([inputs["history"], inputs["world"]["rgb"]], dim=2),
            "text": inputs["text"],
            "text_mask": inputs["text_mask"],
        }
        if self.codec is not None:
            batch["afd"] = torch.rand(batch_size, *self.shapes()["fields"], generator=generator).to(device)
        if "heat" in inputs["world"]:
            batch["heat"] = inputs["world"]["heat"]
        if robot and self.action is not None:
            batch.update(action=inputs["action"], state=inputs["state"])
        return batch
