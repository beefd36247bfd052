"""The training loop: resume, then per step the optimiser step, the log, validation and checkpoints.

The step itself is :class:`awam_dist.train.step.TrainStep` (the SPMD micro-batch sequence and
the update): a human micro-batch calls the World only, a robot micro-batch the World and the
Action Expert (World-only during the warmup; the codec alone during calibration; Stage II runs
the frozen World without autograd), and every step's log read checks that the ranks agreed. How
gradients are reduced across micro-batches is the engine's business (engine.py). Loss terms are
averaged over all ranks for the log; a non-finite loss or gradient norm skips the update
(counted), and ``train.max_skipped_in_row`` such steps in a row stop the run.

No host syncs inside a step: loss terms are reduced on the device, the skip is decided there
(engine.optimizer_step with a device flag), and the host reads the step's values (terms, norm,
skip flag, CUDA-event timings) once per ``log.every`` steps, and always before a checkpoint,
validation, a preview and the last step, in one device-to-host copy (metrics.read_values). Every
step still gets its row in metrics.jsonl, written at the read; the skipped-step counters and the
``max_skipped_in_row`` stop are updated from those values, so with ``log.every`` > 1 the run stops
at the read after the limit is reached (at most ``log.every - 1`` steps later).

Fault injection for the fault-tolerance test: with ``AWAM_FAULT_AT_STEP=k`` the rank
``AWAM_FAULT_RANK`` (default: the last) kills itself before step k + 1 on the first
attempt of a launch (TORCHELASTIC_RESTART_COUNT 0), so a launcher with restarts resumes.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from awam_dist.config import Config, ConfigError, load_config, to_yaml
from awam_dist.data.shards import ShardSource
from awam_dist.data.synthetic import SyntheticSource
from awam_dist.distributed.checkpoint import (
    BAD,
    CONFIG,
    Checkpointer,
    ObjectState,
    agreed,
    init_reference,
    init_source,
    rank_key,
    read_init_reference,
    rng_state,
    set_rng_state,
    verified_init,
)
from awam_dist.distributed.engine import build_engine
from awam_dist.distributed.env import DistEnv
from awam_dist.distributed.verify import DamagedCheckpoint, read_meta, refuse_damaged_export, verify_checkpoint
from awam_dist.train import schedule as curriculum
from awam_dist.train.flops import device_peak_flops
from awam_dist.train.metrics import HostReads, MetricsWriter, StepTimer, event_seconds, peak_memory_bytes, read_values
from awam_dist.train.step import TERMS, TrainStep, terms_from_values
from awam_dist.train.validation import Validator, validation_sources

log = logging.getLogger(__name__)

__all__ = ["TooManySkippedSteps", "TrainerState", "train"]
CALIBRATED = 0.5  # a calibrated codec's reconstruction MSE is below this fraction of an all-zero output's


def check_calibration(row: dict) -> None:
    """At the last calibration update: warn if the codec still reconstructs the fields about as well as an all-zero
    output. Fields are mostly empty, so a codec first learns to output nothing and only later the peaks, and its
    latent (the afd flow target) changes a lot when it does: a World trained on it before is trained on a moving
    target (measured on configs/stage1_small.yaml: 20 calibration updates left the codec there, and its
    World-only warmup was spent on that latent; it learns the peaks at about 200). Then log the latent's RMS deviation
    from the empty field's code, which the trainer stored as the afd latent scale (:func:`measure_latent_scale`)."""
    rec, zero = row.get("loss_rec"), row.get("rec_zero")
    if rec is not None and zero and rec > CALIBRATED * zero:
        log.warning("codec calibration ended at step %d with reconstruction MSE %.3g, %.0f%% of an all-zero "
                    "output's %.3g: the codec has not learned the affordance peaks yet, and the World will train on "
                    "an afd latent that is still changing; raise schedule.calibration_steps", row["step"], rec,
                    100 * rec / zero, zero)
    structure = row.get("afd_latent_rms")
    if structure is not None:
        log.info("afd latent after codec calibration (step %d): its RMS deviation from the empty field's code is "
                 "%.3g, measured on this update's training clips and stored as the afd latent scale (it gives the "
                 "fields' structure unit scale in the flow target; checkpoints, exports and bundles carry it)",
                 row["step"], structure)


def measure_latent_scale(module, cfg: Config, done, env: DistEnv) -> None:
    """After the last codec-calibration update: store its afd_latent_rms (the mean over every rank's micro-batches,
    on the device; no host read) as the codec's measured scale (model/codec.py)."""
    codec = getattr(module, "codec", None)
    index = TERMS.index("afd_latent_rms")
    if codec is None or not cfg.model.codec.centre_and_scale or not done.counts[index]:
        return
    codec.set_measured_scale(done.sums[index] / (done.counts[index] * env.world_size))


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


@dataclass
class PendingStep:
    """A step whose device values are not read yet: its host-side row and what the read will fill in."""

    row: dict
    sums: torch.Tensor
    counts: list[int]
    report: object  # engine.StepReport
    timer: StepTimer
    flops: float
    tokens: int
    data_s: float
    prediction_events: list
    host_reads: int | None
    row_tail: dict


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
        "schedule": (saved.schedule, cfg.schedule),
    }
    for key, (before, now) in changes.items():
        if before != now and env.is_main:
            log.warning("resuming with a different %s than %s was trained with: %s -> %s (the run no longer "
                        "continues exactly)", key, checkpoint.name, before, now)


def verify_init(source: Path, env: DistEnv) -> None:
    """Refuse an init whose content differs from its digests (ConfigError naming the files): a checkpoint is
    checked by all ranks, each its share; an exported .safetensors by rank 0 against its FILE.sha256."""
    if source.suffix == ".safetensors":
        try:
            agreed(lambda: refuse_damaged_export(source), env.rank)
        except RuntimeError as exc:
            raise ConfigError(f"run.init_from: {exc}") from None
        return
    problems = verify_checkpoint(source, env.rank, env.world_size)
    if problems:
        raise ConfigError(f"run.init_from: checkpoint {source} is damaged: " + "; ".join(problems))


def initial_weights(cfg: Config, resume: Path | None, env: DistEnv) -> tuple[Path | None, bool]:
    """(where the model's initial weights come from, whether checkpoints store only the trainable parameters).

    A fresh run with ``run.init_from`` reads that source (a run directory means the checkpoint its
    ``checkpoints/best`` names, else its newest complete one; fixed now); if it also freezes
    modules, its checkpoints leave them to that source. A resumed run takes the source its checkpoint recorded, checked against its
    fingerprint, whatever ``run.init_from`` says now.
    """
    if resume is None:
        if not cfg.run.init_from:
            return None, False
        try:
            source = Path(agreed(lambda: str(init_source(cfg.run.init_from)), env.rank))
        except RuntimeError as exc:
            raise ConfigError(f"run.init_from: {exc}") from None
        verify_init(source, env)
        return source, bool(cfg.train.freeze)

    def recorded() -> str | None:
        path = verified_init(resume)
        return None if path is None else str(path)

    found = agreed(recorded, env.rank)
    if found is None:
        return None, False
    verify_init(Path(found), env)
    try:
        named = str(init_source(cfg.run.init_from, warn=False)) if cfg.run.init_from else found
    except ValueError:
        named = None
    if named != found and env.is_main:
        log.warning("run.init_from now names %s; the resumed run keeps the frozen modules of %s, which its "
                    "checkpoints were trained on", cfg.run.init_from, found)
    return Path(found), True


def next_sound_checkpoint(checkpointer: Checkpointer, damaged: DamagedCheckpoint, cfg: Config, env: DistEnv) -> Path:
    """The checkpoint to resume from after ``damaged`` failed verification as it loaded (set aside by
    :meth:`Checkpointer.fall_back`). This launch built its model to be loaded, not initialised: when no sound
    checkpoint is left it stops, and a relaunch starts the run fresh."""
    resume = checkpointer.fall_back(damaged)
    if resume is None:
        raise RuntimeError(f"no checkpoint of {checkpointer.root} verifies (the damaged ones are in "
                           f"{checkpointer.root / BAD}); relaunch to start this run fresh")
    check_resumed_config(cfg, resume, env)  # a run's checkpoints share one init (init.json): no other change
    return resume


def train(cfg: Config, env: DistEnv) -> TrainerState:
    run_dir, resolved = Path(cfg.run.dir), to_yaml(cfg)
    if env.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / CONFIG).write_text(resolved)
    checkpointer = Checkpointer(run_dir, cfg.checkpoint, env.rank, env.world_size, config_yaml=resolved)
    resume = checkpointer.resolve(cfg.run.resume)
    if resume is not None:
        check_resumed_config(cfg, resume, env)
    init, trainable_only = initial_weights(cfg, resume, env)
    if trainable_only and env.is_main:
        checkpointer.init_reference = read_init_reference(resume) if resume is not None else init_reference(init)
    # a resumed run (or one initialised from another run) gets every value from the checkpoint
    fresh = resume is None and init is None
    engine = build_engine(cfg, env, initialise=fresh, pretrained=cfg.run.wan_weights if fresh else None)
    if cfg.data.source == "shards":
        source = ShardSource.from_config(cfg, engine.module, env.rank, env.world_size)
    else:
        source = SyntheticSource(cfg, engine.module, env.rank, env.world_size)
    state = TrainerState()
    init_row = {}  # what a fresh run was initialised from, written into its first metrics row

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

    schedule_json = json.dumps(asdict(cfg.schedule), sort_keys=True)

    def set_curriculum(loaded: dict) -> None:  # the curriculum is a function of (schedule, step): only compare
        if loaded["schedule"] != schedule_json and env.is_main:
            log.warning("the checkpoint's curriculum was %s; this run's is %s", loaded["schedule"], schedule_json)

    states = {**engine.checkpoint_states(trainable_only), "trainer": ObjectState(lambda: asdict(state), state.load),
              "curriculum": ObjectState(lambda: {"schedule": schedule_json}, set_curriculum),
              rank_key(env.rank): ObjectState(rank_state, set_rank_state)}

    if resume is not None:
        if init is not None:  # the frozen modules the checkpoint leaves out
            engine.load_model_weights(init)
        while True:
            saved_world = read_meta(resume)["world_size"]
            to_load = dict(states)
            if saved_world != env.world_size:
                del to_load[rank_key(env.rank)]
            try:
                checkpointer.load(resume, to_load, engine.native_load)
                break
            except DamagedCheckpoint as damaged:  # found while it loaded: the next newest is loaded over it
                resume = next_sound_checkpoint(checkpointer, damaged, cfg, env)
        if saved_world != env.world_size:
            source.restart(state.step)
            if env.is_main:
                log.warning("checkpoint %s was written by %d ranks, this run has %d: model and optimiser were "
                            "resharded; data positions restart deterministically from step %d", resume, saved_world,
                            env.world_size, state.step)
        if env.is_main:
            log.info("resumed from %s at step %d", resume, state.step)
    elif init is not None:
        engine.load_model_weights(init)
        init_row = {"init_from": str(init), "init_step": read_meta(init)["step"] if init.is_dir() else None}
        if env.is_main:
            log.info("initialised from %s (step %s)", init, init_row["init_step"])

    metrics = MetricsWriter(run_dir, env.is_main, state.step, cfg.train.steps, cfg.log.wandb, cfg.log.wandb_project,
                            config=asdict(cfg))
    best = cfg.checkpoint.best_metric  # each checkpoint's value of it picks checkpoints/best
    validator = (Validator(cfg, engine.module, env.device, run_dir, env.rank, env.world_size)
                 if validation_sources(cfg) and (cfg.log.val_every or cfg.log.preview_every) else None)
    if best.startswith("val/") and validator is None and env.is_main:
        log.warning("checkpoint.best_metric=%s, but this run validates nothing (log.val_every, data.validation, "
                    "data.holdout): no checkpoints/best", best)
    grad_accum, batch_size = cfg.train.grad_accum, cfg.train.micro_batch_size
    peak = device_peak_flops(env.device)
    end = cfg.train.stop_at or cfg.train.steps
    host_reads = HostReads() if os.environ.get("AWAM_COUNT_HOST_READS") == "1" else None
    train_step = TrainStep(cfg, env, engine, source, end, watch=host_reads)
    pending: list[PendingStep] = []
    trained_since = None  # when the last validation ended (the training time it is compared with starts there)

    def validation_row(row: dict, since: float | None) -> dict:
        """A validation's metrics, with the share of wall time it took against the training before it."""
        if since is not None:
            row["val/time_frac"] = row["val/seconds"] / max(time.perf_counter() - since - row["val/seconds"], 1e-9)
            if row["val/time_frac"] > cfg.log.val_time_budget and env.is_main:
                log.warning("validation took %.1f s, %.0f%% of the training time since the last one (budget "
                            "log.val_time_budget %.0f%%): raise log.val_every or log.val_batch_size, or lower "
                            "data.val_clips", row["val/seconds"], 100 * row["val/time_frac"],
                            100 * cfg.log.val_time_budget)
        return row

    def read_pending() -> list[dict]:
        """Read every pending step's device values at once and make their rows (the log read)."""
        values = read_values([v for p in pending for v in (p.sums, p.report.grad_norm, p.report.skipped)])
        rows = []
        for i, p in enumerate(pending):
            sums, grad_norm, skipped = values[3 * i: 3 * i + 3]
            logged = terms_from_values(sums, p.counts, env)
            grad_norm = grad_norm[0] if isinstance(grad_norm, list) else float(grad_norm)
            skipped = bool(skipped[0] if isinstance(skipped, list) else skipped)
            state.skipped_steps += skipped
            state.skipped_in_row = state.skipped_in_row + 1 if skipped else 0
            elapsed, ranks = p.timer.seconds(), env.world_size
            row = {**p.row, **logged, **p.row_tail, "grad_norm": grad_norm, "skipped": skipped,
                   "skipped_steps": state.skipped_steps,
                   "samples_per_s": grad_accum * batch_size * ranks / elapsed,
                   "tokens_per_s": p.tokens * ranks / elapsed,
                   "mfu": p.flops / elapsed / peak if peak else None,  # per rank: every rank does the same work
                   "mem_peak_bytes": peak_memory_bytes(env.device), "data_wait_frac": p.data_s / elapsed}
            if p.prediction_events:  # on CUDA: this rank's time, from events (no sync in the step)
                row["predicted_world_s"] = event_seconds(p.prediction_events)
            if p.host_reads is not None:
                row["host_reads"] = p.host_reads
            rows.append((row, state.skipped_in_row))
        pending.clear()
        return rows

    while state.step < end:
        inject_fault(state.step, env)
        timer = StepTimer(env.device)
        reads_before = host_reads.count if host_reads is not None else 0
        done = train_step(state.step, before_update=checkpointer.wait_staged)  # an async save copies first
        timer.stop()
        state.step += 1
        plan, plans = done.plan, done.plans
        if plan.phase == curriculum.CALIBRATION and state.step == cfg.schedule.calibration_steps:
            measure_latent_scale(engine.module, cfg, done, env)
        record = PendingStep(
            row={"step": state.step, "stage": plan.stage, "phase": plan.phase, "kind": done.kinds,
                 "path": [p.name for p in plans]},
            sums=done.sums, counts=done.counts, report=done.report, timer=timer, flops=done.flops,
            tokens=done.tokens, data_s=done.data_s, prediction_events=engine.module.take_prediction_events(),
            host_reads=host_reads.count - reads_before if host_reads is not None else None,
            row_tail={"lambda_action": plan.lambda_action, "p_joint": plan.p_joint, "p_sync": plan.p_sync,
                      "p_predicted_world": plan.p_predicted_world, "lr": done.report.lr})
        if plan.phase == curriculum.ADAPTATION:
            record.row_tail["predicted_samples"] = sum(p.predicted_samples for p in plans) * env.world_size
            record.row_tail["adaptation_samples"] = grad_accum * batch_size * env.world_size
        pending.append(record)
        save = state.step % cfg.checkpoint.every == 0 or state.step == end
        validate = validator is not None and bool(
            cfg.log.val_every and (state.step % cfg.log.val_every == 0 or state.step == 1)
            or save and best.startswith("val/"))  # a checkpoint's score for checkpoints/best
        preview = validator is not None and cfg.log.preview_every and (state.step % cfg.log.preview_every == 0
                                                                       or state.step == end)
        if save or validate or preview or state.step % cfg.log.every == 0:  # the log read
            rows = read_pending()
            if validate:  # every rank evaluates (the SPMD rule); rank 0 writes
                rows[-1][0].update(validation_row(validator.losses(engine.module), trained_since))
                trained_since = time.perf_counter()
            if preview:
                rows[-1][0].update(validator.preview(engine.module, state.step))
            for row, skipped_in_row in rows:
                metrics.write({**row, **init_row})
                init_row = {}
                if env.is_main and row["phase"] == curriculum.CALIBRATION and (
                        row["step"] == cfg.schedule.calibration_steps):
                    check_calibration(row)
                if skipped_in_row >= cfg.train.max_skipped_in_row:
                    raise TooManySkippedSteps(f"{skipped_in_row} steps in a row had a non-finite loss or gradient "
                                              f"(last at step {row['step']}); see {metrics.path}")
            if save:
                checkpointer.save(state.step, states, engine.native_save, score=rows[-1][0].get(best))
        checkpointer.poll()
    checkpointer.close()
    source.close()  # DataLoader workers end before the process group does
    metrics.close()
    return state
