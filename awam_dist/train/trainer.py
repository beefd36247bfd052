"""The training loop, in one file: resume, then per step the SPMD micro-batch sequence, update, log, save.

Per optimiser step the sampler names the kind of every micro-batch from (seed, step) alone
(data/sampler.py), so all ranks run the same modules in the same order: a human
micro-batch calls the World only, a robot micro-batch the World and the Action Expert
(and every step checks that the ranks agreed). How gradients are reduced across
micro-batches is the engine's business (engine.py). Loss terms are averaged over all ranks
for the log; a non-finite loss or gradient norm skips the update (counted), and
``train.max_skipped_in_row`` such steps in a row stop the run.

Fault injection for the fault-tolerance test: with ``AWAM_FAULT_AT_STEP=k`` the rank
``AWAM_FAULT_RANK`` (default: the last) kills itself before step k + 1 on the first
attempt of a launch (TORCHELASTIC_RESTART_COUNT 0), so a launcher with restarts resumes.
"""

from __future__ import annotations

import json
import logging
import math
import os
import signal
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.distributed as dist

from awam_dist.config import Config, ConfigError, load_config, to_yaml
from awam_dist.data.sampler import HUMAN, ROBOT, batch_kinds
from awam_dist.data.shards import ShardSource
from awam_dist.data.synthetic import SyntheticSource
from awam_dist.dist.checkpoint import (
    CONFIG,
    Checkpointer,
    ObjectState,
    rank_key,
    read_meta,
    rng_state,
    set_rng_state,
)
from awam_dist.dist.engine import build_engine
from awam_dist.dist.env import DistEnv
from awam_dist.train.metrics import MetricsWriter

log = logging.getLogger(__name__)

TERMS = ("loss", "loss_rgb", "loss_afd", "loss_heat", "loss_rec", "loss_action")


class TooManySkippedSteps(RuntimeError):
    """Non-finite losses or gradients in too many consecutive steps."""


@dataclass
class TrainerState:
    step: int = 0  # optimiser steps done
    skipped_steps: int = 0
    skipped_in_row: int = 0

    def load(self, state: dict) -> None:
        for key, value in state.items():
            setattr(self, key, int(value))


def inject_fault(step: int, env: DistEnv) -> None:
    at = os.environ.get("AWAM_FAULT_AT_STEP")
    if at is None or int(at) != step or os.environ.get("TORCHELASTIC_RESTART_COUNT", "0") != "0":
        return
    if env.rank == int(os.environ.get("AWAM_FAULT_RANK", env.world_size - 1)):
        log.warning("AWAM_FAULT_AT_STEP=%s: rank %d kills itself", at, env.rank)
        os.kill(os.getpid(), signal.SIGKILL)


# The model parts each kind of micro-batch runs (the SPMD rule: human micro-batches never call the Action Expert).
PARTS_RUN = {HUMAN: frozenset({"world", "codec"}), ROBOT: frozenset({"world", "action", "codec"})}


def parts_pending(later_kinds: list[str]) -> frozenset[str]:
    """Model parts that a later micro-batch of the step runs."""
    return frozenset().union(*(PARTS_RUN[kind] for kind in later_kinds))


def reduce_terms(terms: list[tuple[str, dict[str, torch.Tensor]]], env: DistEnv, bad_samples: int) -> dict:
    """Means over all ranks and micro-batches; loss_action over robot micro-batches only (absent if none);
    'bad_samples' summed over ranks.

    Also checks the SPMD rule at run time: every rank must have run the same kinds, or the step stops
    with an error instead of hanging in a later collective.
    """
    zero = torch.zeros((), dtype=torch.float64, device=env.device)
    sums = torch.stack([sum((micro[name].double() for _, micro in terms if name in micro), zero) for name in TERMS]
                       + [zero + bad_samples])
    counts = [sum(name in micro for _, micro in terms) for name in TERMS]
    code = float(sum(2 ** i for i, (kind, _) in enumerate(terms) if kind == ROBOT))
    guard = torch.tensor([code, -code], dtype=torch.float64, device=env.device)
    dist.all_reduce(sums)
    dist.all_reduce(guard, op=dist.ReduceOp.MAX)
    if guard[0] != -guard[1]:
        raise RuntimeError("ranks ran different micro-batch kinds in one step (the SPMD rule of DESIGN section 3 "
                           "is broken): the kind sequence must come from data/sampler.py alone")
    totals = sums.tolist()
    means = {name: totals[i] / (counts[i] * env.world_size) for i, name in enumerate(TERMS) if counts[i]}
    return {**means, "bad_samples": int(totals[-1])}


def check_resumed_config(cfg: Config, checkpoint: Path, env: DistEnv) -> None:
    """A resumed run must build the same model; a changed seed or batch is allowed but said aloud."""
    saved_file = checkpoint / CONFIG
    if not saved_file.is_file():
        return
    saved = load_config(saved_file)
    if saved.model != cfg.model:
        raise ConfigError(f"the model config differs from the one checkpoint {checkpoint} was trained with "
                          f"({saved_file}); resume with that model, or start a new run.dir")
    changes = {
        "run.seed": (saved.run.seed, cfg.run.seed),
        "train.grad_accum": (saved.train.grad_accum, cfg.train.grad_accum),
        "global micro-batch (train.micro_batch_size x ranks)": (
            saved.train.micro_batch_size * read_meta(checkpoint)["world_size"],
            cfg.train.micro_batch_size * env.world_size),
        "data": (saved.data, cfg.data),
    }
    for key, (before, now) in changes.items():
        if before != now and env.is_main:
            log.warning("resuming with a different %s than %s was trained with: %s -> %s (the run no longer "
                        "continues exactly)", key, checkpoint.name, before, now)


def train(cfg: Config, env: DistEnv) -> TrainerState:
    run_dir, resolved = Path(cfg.run.dir), to_yaml(cfg)
    if env.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / CONFIG).write_text(resolved)
    checkpointer = Checkpointer(run_dir, cfg.checkpoint, env.rank, env.world_size, config_yaml=resolved)
    resume = checkpointer.resolve(cfg.run.resume)
    if resume is not None:
        check_resumed_config(cfg, resume, env)
    engine = build_engine(cfg, env, initialise=resume is None)  # a resumed model gets every value from DCP
    if cfg.data.source == "shards":
        source = ShardSource.from_config(cfg, engine.module, env.rank, env.world_size)
    else:
        source = SyntheticSource(cfg, engine.module, env.rank, env.world_size)
    state = TrainerState()

    # The data position goes in as one JSON string: DCP loads into the structure of the current state, and a
    # reader's state (buffers, positions) changes its shape as it runs.
    def rank_state() -> dict:
        return {"data": json.dumps(source.state_dict()), "rng": rng_state()}

    def set_rank_state(loaded: dict) -> None:
        set_rng_state(loaded["rng"])
        try:
            source.load_state_dict(json.loads(loaded["data"]))
        except ValueError as exc:  # the shard list or the worker count changed since the save
            log.warning("rank %d cannot continue its data position (%s); it restarts deterministically from "
                        "step %d", env.rank, exc, state.step)
            source.restart(state.step)

    states = {**engine.checkpoint_states(), "trainer": ObjectState(lambda: asdict(state), state.load),
              rank_key(env.rank): ObjectState(rank_state, set_rank_state)}

    if resume is not None:
        saved_world = read_meta(resume)["world_size"]
        to_load = dict(states)
        if saved_world != env.world_size:
            del to_load[rank_key(env.rank)]
        checkpointer.load(resume, to_load, engine.native_load)
        if saved_world != env.world_size:
            source.restart(state.step)
            if env.is_main:
                log.warning("checkpoint %s was written by %d ranks, this run has %d: model and optimiser were "
                            "resharded; data positions restart deterministically from step %d", resume, saved_world,
                            env.world_size, state.step)
        if env.is_main:
            log.info("resumed from %s at step %d", resume, state.step)
    elif cfg.run.wan_weights:
        engine.load_pretrained(cfg.run.wan_weights)

    metrics = MetricsWriter(run_dir, env.is_main, state.step, cfg.train.steps)
    grad_accum = cfg.train.grad_accum
    end = cfg.train.stop_at or cfg.train.steps
    while state.step < end:
        inject_fault(state.step, env)
        start = time.perf_counter()
        kinds = batch_kinds(cfg.run.seed, state.step, grad_accum, cfg.data.robot_fraction)
        terms = []
        for micro, kind in enumerate(kinds):
            batch = source.batch(state.step, micro, kind, env.device)
            noise = batch.pop("noise")
            terms.append((kind, engine.micro_step(batch, 1 / grad_accum, parts_pending(kinds[micro + 1:]),
                                                  noise=noise)))
        logged = reduce_terms(terms, env, source.bad_samples)
        report = engine.optimizer_step(skip=not all(math.isfinite(logged[name]) for name in TERMS if name in logged))
        state.step += 1
        state.skipped_steps += report.skipped
        state.skipped_in_row = state.skipped_in_row + 1 if report.skipped else 0
        elapsed = time.perf_counter() - start
        samples = grad_accum * cfg.train.micro_batch_size * env.world_size
        metrics.write({"step": state.step, **logged, "lr": report.lr, "grad_norm": report.grad_norm,
                       "kinds": kinds, "robot_micro_batches": kinds.count(ROBOT), "skipped": report.skipped,
                       "skipped_steps": state.skipped_steps, "samples_per_s": samples / elapsed})
        if state.skipped_in_row >= cfg.train.max_skipped_in_row:
            raise TooManySkippedSteps(f"{state.skipped_in_row} steps in a row had a non-finite loss or gradient "
                                      f"(last at step {state.step}); see {metrics.path}")
        if state.step % cfg.checkpoint.every == 0 or state.step == end:
            checkpointer.save(state.step, states, engine.native_save)
        checkpointer.poll()
    checkpointer.wait()
    source.close()  # DataLoader workers end before the process group does
    metrics.close()
    return state
