"""One optimiser step, the one thing the trainer, tools/bench_train.py and tools/gpu_check.py run.

:class:`TrainStep` runs step ``s``: the sampler names the kind of every micro-batch from (seed, s)
alone (data/sampler.py) and the curriculum its path from (seed, s, micro) (schedule.py), so all
ranks run the same modules in the same order (docs/design.md#the-spmd-rule). For each micro-batch
it takes the batch from the data source (its text padded to a static bucket), starts the copy of the
next one, and has the engine run forward and backward with the parts that a later micro-batch runs
again left pending. It then sums every loss term over micro-batches and ranks on the device, decides
the skip there (a non-finite term), and has the engine update. Nothing in it reads a device value on
the host: :class:`StepResult` holds device tensors, which the trainer reads once per ``log.every``
steps (:func:`terms_from_values`). What the trainer adds around a step is its own: fault injection,
timing, the log row, validation and checkpoints.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field

import torch
import torch.distributed as dist

from awam_dist.config import Config
from awam_dist.data.batches import bucket_text, text_buckets
from awam_dist.data.sampler import HUMAN, ROBOT, batch_kinds
from awam_dist.distributed.env import DistEnv
from awam_dist.shapes import world_stream_tokens
from awam_dist.train import schedule as curriculum
from awam_dist.train.flops import micro_batch_flops

# What tools may use: the step itself, its plans, and which model parts a micro-batch runs (tools/memory_plan.py).
__all__ = ["PARTS_RUN", "TERMS", "StepResult", "TrainStep", "parts_pending", "step_plans"]

TERMS = ("loss", "loss_rgb", "loss_afd", "loss_heat", "loss_rec", "loss_action", "rec_zero", "afd_latent_rms")

COSTS = ("predicted_world_s",)  # summed over a step's micro-batches (then averaged over ranks)


# The model parts that hold gradients after a micro-batch of each path (schedule.py) or kind (its default path).
# The SPMD rule: human micro-batches never call the Action Expert. Stage II's World runs without gradients.
_WORLD, _JOINT = frozenset({"world", "codec"}), frozenset({"world", "action", "codec"})
PARTS_RUN = {curriculum.CODEC_ONLY: frozenset({"codec"}), curriculum.WORLD_ONLY: _WORLD, curriculum.JOINT: _JOINT,
             curriculum.FIXED: _JOINT, curriculum.STAGE2: frozenset({"action"}), HUMAN: _WORLD, ROBOT: _JOINT}


def parts_pending(later: list[str]) -> frozenset[str]:
    """Model parts that a later micro-batch of the step (given by its path or kind) runs."""
    return frozenset().union(*(PARTS_RUN[name] for name in later))


def next_micro(cfg: Config, step: int, micro: int, kinds: list[str], end: int) -> tuple[int, int, str] | None:
    """(step, micro, kind) of the micro-batch after ``micro`` of ``step`` (whose kinds are ``kinds``), None at the end:
    what the data source prefetches while this one computes."""
    if micro + 1 < len(kinds):
        return step, micro + 1, kinds[micro + 1]
    if step + 1 < end:
        return step + 1, 0, batch_kinds(cfg.run.seed, step + 1, cfg.train.grad_accum, cfg.data.robot_fraction)[0]
    return None


def fills_affordance(cfg: Config) -> bool:
    """Stage II makes afd/heat labels from a predicted World for every micro-batch: decided from the config
    (a robot source with ``has_affordance: false``), never from a batch, so every rank runs the same modules."""
    return any(s.kind == ROBOT and not s.has_affordance for s in cfg.data.sources)


def loss_kwargs(plan: curriculum.MicroPlan, cfg: Config) -> dict:
    """The model objective and options for one micro-batch's path."""
    steps, shift = curriculum.predicted_world_schedule(cfg.schedule, cfg.sampler)
    predicted_world = {"predicted_world_steps": steps, "predicted_world_shift": shift}
    if plan.path == curriculum.CODEC_ONLY:
        return {"objective": "calibration"}
    if plan.path == curriculum.WORLD_ONLY:
        return {}
    if plan.path == curriculum.STAGE2:
        inference_times = cfg.schedule.stage2_action_times == "inference"
        return {"objective": "adaptation", "predicted_samples": plan.predicted_samples, **predicted_world,
                "lambda_action": plan.lambda_action, "fill_affordance": fills_affordance(cfg),
                "refinement": (cfg.sampler.refine_strength, cfg.sampler.action_shift) if inference_times else None}
    return {"action_path": plan.path, "sync_tau": plan.sync_tau, "lambda_action": plan.lambda_action,
            "condition": "predicted" if plan.predicted else "clean", **predicted_world}


def micro_inputs(batch: dict, plan: curriculum.MicroPlan) -> tuple[dict, dict]:
    """(model inputs, noise draws) of one micro-batch; a path without the Action Expert drops action and state."""
    noise = batch.pop("noise")
    if plan.path in (curriculum.WORLD_ONLY, curriculum.CODEC_ONLY):
        batch.pop("action", None)
        batch.pop("state", None)
    return batch, noise


def micro_flops(cfg: Config, plan: curriculum.MicroPlan, batch: dict, terms: dict) -> float:
    """Model FLOPs of one micro-batch on this rank (flops.py), with the predicted Worlds it made."""
    return micro_batch_flops(cfg.model, plan.name, batch["text"].shape[1], batch["rgb"].shape[0],
                             int(terms.get("predicted_world_samples", 0)),
                             curriculum.predicted_world_schedule(cfg.schedule, cfg.sampler)[0],
                             world_trained="world" not in cfg.train.freeze)


def reduce_terms_on_device(terms: list[tuple[str, dict[str, torch.Tensor]]], env: DistEnv, bad_samples: int
                           ) -> tuple[torch.Tensor, list[int]]:
    """Sums over all ranks and micro-batches of every term, then 'bad_samples', then the SPMD guard (2 values), as
    one float64 device tensor (nothing read by the host), and each term's micro-batch count (known on the host)."""
    zero = torch.zeros((), dtype=torch.float64, device=env.device)
    names = TERMS + COSTS
    sums = torch.stack([sum((micro[name].double() for _, micro in terms if name in micro), zero) for name in names]
                       + [zero + bad_samples])
    counts = [sum(name in micro for _, micro in terms) for name in names]
    code = float(sum(2 ** i for i, (kind, _) in enumerate(terms) if kind == ROBOT))
    guard = torch.stack([zero + code, zero - code])  # made on the device: no host-to-device copy (a sync on CUDA)
    dist.all_reduce(sums)
    dist.all_reduce(guard, op=dist.ReduceOp.MAX)
    return torch.cat([sums, guard]), counts


def finite_terms(sums: torch.Tensor) -> torch.Tensor:
    """Device bool: every loss term this step computed is finite (decides the skip without a host read). A term
    no micro-batch computed sums to 0, so all terms are checked at once (no index tensor to copy over)."""
    return torch.isfinite(sums[:len(TERMS)]).all()


def terms_from_values(values: list[float], counts: list[int], env: DistEnv) -> dict:
    """The logged means of :func:`reduce_terms_on_device`'s values, read on the host: over all ranks and
    micro-batches, loss_action over robot micro-batches only (absent if none), 'bad_samples' summed over ranks.
    Checks the SPMD rule: a rank that ran other kinds than the rest stops every rank here with an error instead
    of hanging in a later collective."""
    if values[-2] != -values[-1]:
        raise RuntimeError("ranks ran different micro-batch kinds in one step (the SPMD rule, "
                           "docs/design.md#the-spmd-rule, is broken): the kind sequence must come from "
                           "data/sampler.py alone")
    means = {name: values[i] / (counts[i] * env.world_size) for i, name in enumerate(TERMS) if counts[i]}
    costs = {name: values[len(TERMS) + i] / env.world_size for i, name in enumerate(COSTS) if counts[len(TERMS) + i]}
    return {**means, **costs, "bad_samples": int(values[len(TERMS) + len(COSTS)])}


def step_plans(cfg: Config, step: int) -> tuple[curriculum.StepPlan, list[str], list[curriculum.MicroPlan]]:
    """Step ``step``'s plan, its micro-batch kinds and their paths: functions of (config, seed, step) alone."""
    plan = curriculum.step_plan(cfg.schedule, step)
    kinds = batch_kinds(cfg.run.seed, step, cfg.train.grad_accum, cfg.data.robot_fraction)
    plans = [curriculum.micro_plan(cfg.schedule, plan, cfg.run.seed, step, micro, kind,
                                   cfg.train.micro_batch_size, cfg.train.grad_accum, cfg.model.loss.action,
                                   cfg.model.streams.independent_pipeline)
             for micro, kind in enumerate(kinds)]
    return plan, kinds, plans


@dataclass
class StepResult:
    """What one step did: its plans on the host, its loss sums and engine report on the device."""

    step: int  # the step's index (the optimiser steps done before it)
    plan: curriculum.StepPlan
    kinds: list[str]  # each micro-batch's kind (human | robot)
    plans: list[curriculum.MicroPlan]  # each micro-batch's path
    sums: torch.Tensor  # reduce_terms_on_device: every term summed over micro-batches and ranks, then the guard
    counts: list[int]  # each term's micro-batch count
    report: object  # the engine's StepReport (device tensors when the skip was decided there)
    flops: float  # model FLOPs on this rank
    tokens: int  # World tokens on this rank
    data_s: float  # time blocked on the data loader
    seconds: dict = field(default_factory=dict)  # with a clock: 'batch', 'compute' (summed over micro-batches),
    #                                              'update'


class TrainStep:
    """Runs optimiser steps of a run: ``step(s)`` does step ``s`` and returns its :class:`StepResult`.

    ``end`` (the run's last step) lets the last micro-batch of a step prefetch the next step's first.
    ``watch`` is entered around the device work (the trainer's host-read counter). ``clock``, when
    given, is read between the parts of the step (a benchmark's synchronising clock; the trainer
    passes none, so nothing waits for the device).
    """

    def __init__(self, cfg: Config, env: DistEnv, engine, source, end: int | None = None,
                 watch: AbstractContextManager | None = None, clock: Callable[[], float] | None = None):
        self.cfg, self.env, self.engine, self.source = cfg, env, engine, source
        self.end = cfg.train.steps if end is None else end
        self.watch = watch if watch is not None else nullcontext()
        self.clock = clock
        self.buckets = text_buckets(cfg)  # static text shapes for compiled blocks
        self.tokens_per_sample = sum(world_stream_tokens(cfg.model).values())

    def __call__(self, step: int, before_update: Callable[[], None] | None = None) -> StepResult:
        """Step ``step``; ``before_update`` runs right before the parameters change (an async save's staging)."""
        cfg, env, engine, source = self.cfg, self.env, self.engine, self.source
        plan, kinds, plans = step_plans(cfg, step)
        clock = self.clock or (lambda: 0.0)
        seconds = dict.fromkeys(("batch", "compute", "update"), 0.0)
        terms, flops, tokens = [], 0.0, 0
        waited = source.wait_s  # data wait: time blocked on the loader only
        for micro, (kind, micro_plan) in enumerate(zip(kinds, plans)):
            start = clock()
            batch, noise = micro_inputs(bucket_text(source.batch(step, micro, kind, env.device), self.buckets),
                                        micro_plan)
            upcoming = next_micro(cfg, step, micro, kinds, self.end)
            if upcoming is not None:  # its copy to the device overlaps this micro-batch's compute
                source.prefetch(*upcoming, env.device)
            pending = parts_pending([p.path for p in plans[micro + 1:]])
            loaded = clock()
            with self.watch:
                terms.append((kind, engine.micro_step(batch, 1 / len(kinds), pending, PARTS_RUN[micro_plan.path],
                                                      noise=noise, **loss_kwargs(micro_plan, cfg))))
            seconds["batch"] += loaded - start
            seconds["compute"] += clock() - loaded
            flops += micro_flops(cfg, micro_plan, batch, terms[-1][1])
            tokens += cfg.train.micro_batch_size * self.tokens_per_sample * (micro_plan.path != curriculum.CODEC_ONLY)
        data_s = source.wait_s - waited
        start = clock()
        with self.watch:
            sums, counts = reduce_terms_on_device(terms, env, source.bad_samples)
            if before_update is not None:
                before_update()
            report = engine.optimizer_step(skip=~finite_terms(sums))
        seconds["update"] = clock() - start
        return StepResult(step, plan, kinds, plans, sums, counts, report, flops, tokens, data_s,
                          seconds if self.clock else {})
