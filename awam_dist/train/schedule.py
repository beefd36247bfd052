"""The training curriculum as pure functions of the step (docs/design.md#stage-i-curriculum), from ``schedule`` in the run config.

Stage I runs three phases, counted in optimiser updates from the start of the run:

1. ``calibration`` (``calibration_steps``): the Scalar Affordance codec alone learns to
   reconstruct the fields (L_rec); neither expert runs.
2. ``world_warmup`` (``world_warmup_steps``; the paper: 7,000 for the full 11-slot World of
   5 RGB + 3 afd + 3 heat slots, 5,000 for an 8-slot one, set by the ablation layers that
   remove a stream): the World objective only; robot micro-batches also run World-only.
3. ``action``: robot micro-batches add the Action loss with weight ``loss.action x
   lambda_action``. Every ramp below counts from the start of this phase.

Stage II has one phase, ``adaptation``: the World is frozen and every robot micro-batch
trains the Action Expert; of its samples, a fraction ``stage2_predicted_fraction`` (0.25)
read completed predicted Worlds and the rest frozen World features at random noise levels.
The count per micro-batch is ``floor(f (m + 1) B) - floor(f m B)`` for global micro-batch
``m`` of ``B`` samples, so the fraction is exact over the run and equal on every rank.
``stage2_action_times`` chooses the action's flow times: ``independent`` draws tau_A apart from
tau_W (as ``model.loss.tau_shift`` draws both); ``inference`` trains the times the sampler
evaluates, tau_A = tau_W on the noisy-World samples (the joint phase runs the Action on the
World's grid) and the refinement's range (0, ``sampler.refine_strength``] at
``sampler.action_shift`` on the predicted-World ones (the refinement reads the completed World).
With shift 5 and independent times only 6% of the predicted-World samples fall in that range.

A :class:`Ramp` moves linearly from ``start`` to ``end`` over ``steps`` updates beginning
``delay`` updates into the Action phase (``steps: 0`` jumps to ``end``):

- ``lambda_action``: the Action loss weight, 0 -> 1;
- ``p_joint``: probability that a robot micro-batch takes the joint path (action denoised on
  the noisy World's features at tau_W) rather than the fixed-World path (the World completed,
  at tau = 0, its features detached); fixed-World conditioning is emphasised early
  (``start`` below 0.5), then the ramp moves toward the joint path. With the independent
  pipeline (``model.streams.independent_pipeline``) there is no joint path: every robot
  micro-batch takes the fixed-World path and ``p_predicted_world`` alone shapes it;
- ``p_sync``: probability of synchronised timesteps tau_A = tau_W (otherwise independent);
- ``p_predicted_world``: within the fixed-World path, probability that the completed World is
  the model's own prediction rather than the detached clean targets; 0 -> 1. A predicted World
  is made as inference makes it (:func:`predicted_world_schedule`).

The draws are made **per micro-batch** from ``stable_seed(seed, step, micro)``: the paths run
different modules (the fixed path calls the World twice, a predicted World several more
times), and every rank must run the same ones (docs/design.md#the-spmd-rule). Everything here is a
function of the configuration and the step, so a resumed run continues the curriculum
exactly; the checkpoint stores the schedule it was trained with and a resume under a
different one is said aloud.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from awam_dist.config import Ramp, SamplerConfig, ScheduleConfig  # noqa: F401 (the curriculum's schema)
from awam_dist.data.sampler import ROBOT
from awam_dist.seeding import stable_seed

CALIBRATION, WORLD_WARMUP, ACTION, ADAPTATION = "calibration", "world_warmup", "action", "adaptation"
HASH_RANGE = 2.0 ** 63

# What one micro-batch runs (``MicroPlan.path``).
CODEC_ONLY, WORLD_ONLY, JOINT, FIXED, STAGE2 = "codec", "world", "joint", "fixed", "stage2"


@dataclass(frozen=True)
class StepPlan:
    """What the curriculum says for one optimiser step (the values logged in metrics.jsonl)."""

    stage: str
    phase: str
    lambda_action: float
    p_joint: float
    p_sync: float
    p_predicted_world: float


@dataclass(frozen=True)
class MicroPlan:
    """How one micro-batch is trained: its path, whether tau_A = tau_W, its condition World, its Action weight."""

    path: str  # CODEC_ONLY | WORLD_ONLY | JOINT | FIXED | STAGE2
    sync_tau: bool = False
    predicted: bool = False  # FIXED: the condition is a predicted World (else the clean targets)
    predicted_samples: int = 0  # STAGE2: samples of the micro-batch that read a predicted World
    lambda_action: float = 0.0

    @property
    def name(self) -> str:
        """A short label for the log: codec, world, joint, fixed-clean, fixed-predicted, stage2."""
        return f"{FIXED}-{'predicted' if self.predicted else 'clean'}" if self.path == FIXED else self.path


def phase_of(cfg: ScheduleConfig, step: int) -> str:
    """The phase of the update that follows ``step`` completed updates."""
    if cfg.stage == "stage2":
        return ADAPTATION
    if step < cfg.calibration_steps:
        return CALIBRATION
    if step < cfg.calibration_steps + cfg.world_warmup_steps:
        return WORLD_WARMUP
    return ACTION


def step_plan(cfg: ScheduleConfig, step: int) -> StepPlan:
    """The curriculum's values for the update that follows ``step`` completed updates."""
    phase = phase_of(cfg, step)
    if phase == ADAPTATION:
        return StepPlan(cfg.stage, phase, cfg.lambda_action.end, 1.0, 0.0, cfg.stage2_predicted_fraction)
    t = step - cfg.calibration_steps - cfg.world_warmup_steps  # updates into the Action phase
    lam = cfg.lambda_action.at(t) if phase == ACTION else 0.0
    return StepPlan(cfg.stage, phase, lam, cfg.p_joint.at(t), cfg.p_sync.at(t), cfg.p_predicted_world.at(t))


def uniform(seed: int, step: int, micro: int, what: str) -> float:
    """A number in [0, 1) from (seed, step, micro, what) alone: the same on every rank."""
    return stable_seed(seed, "curriculum", step, micro, what) / HASH_RANGE


def predicted_world_schedule(cfg: ScheduleConfig, sampler: SamplerConfig) -> tuple[int, float]:
    """(Euler steps, shift) of every predicted World in training (Stage I fixed path, Stage II).

    Inference's World schedule (``sampler.world_steps`` at ``sampler.world_shift``), so the Worlds
    that train refinement come from the distribution refinement sees. ``predicted_world_steps > 0``
    takes fewer steps at the same shift: an explicit cost trade-off (each step is a World forward
    per predicted sample) whose effect the policy benchmark measures.
    """
    return cfg.predicted_world_steps or sampler.world_steps, sampler.world_shift


def predicted_count(fraction: float, global_micro: int, batch_size: int) -> int:
    """Samples of global micro-batch ``global_micro`` that read a predicted World (exact over the run)."""
    return (math.floor(fraction * (global_micro + 1) * batch_size + 1e-9)
            - math.floor(fraction * global_micro * batch_size + 1e-9))


def micro_plan(cfg: ScheduleConfig, plan: StepPlan, seed: int, step: int, micro: int, kind: str,
               batch_size: int, grad_accum: int, action_weight: float = 1.0, independent: bool = False) -> MicroPlan:
    """The path of micro-batch ``micro`` of the update after ``step`` (``action_weight``: ``model.loss.action``;
    ``independent``: ``model.streams.independent_pipeline``, every robot micro-batch on the fixed path)."""
    lam = action_weight * plan.lambda_action
    if plan.phase == CALIBRATION:
        return MicroPlan(CODEC_ONLY)
    if plan.phase == ADAPTATION:
        if kind != ROBOT:
            raise ValueError("Stage II trains on robot micro-batches only (set data.robot_fraction: 1.0)")
        return MicroPlan(STAGE2, predicted_samples=predicted_count(
            cfg.stage2_predicted_fraction, step * grad_accum + micro, batch_size), lambda_action=lam)
    if kind != ROBOT or plan.phase == WORLD_WARMUP:
        return MicroPlan(WORLD_ONLY)
    predicted = uniform(seed, step, micro, "predicted") < plan.p_predicted_world
    if independent:  # no noisy World for the action to share a time with
        return MicroPlan(FIXED, predicted=predicted, lambda_action=lam)
    sync = uniform(seed, step, micro, "sync") < plan.p_sync
    if uniform(seed, step, micro, "joint") < plan.p_joint:
        return MicroPlan(JOINT, sync_tau=sync, lambda_action=lam)
    return MicroPlan(FIXED, sync_tau=sync, predicted=predicted, lambda_action=lam)
