"""The curriculum (awam_dist/train/schedule.py): every ramp and phase at its boundaries, the per-micro-batch
draws, the Stage II split, and the objective each path asks the model for."""

from __future__ import annotations

import pytest

from awam_dist.config import ConfigError, load_config
from awam_dist.data.sampler import HUMAN, ROBOT
from awam_dist.train import schedule as S
from awam_dist.train.trainer import PARTS_RUN, loss_kwargs, parts_pending
from tests.launch import TOY


def test_ramp_boundaries():
    ramp = S.Ramp(start=0.2, end=1.0, steps=4, delay=2)
    assert [ramp.at(t) for t in (-5, 0, 1, 2)] == [0.2, 0.2, 0.2, 0.2]
    assert ramp.at(3) == pytest.approx(0.4) and ramp.at(4) == pytest.approx(0.6) and ramp.at(5) == pytest.approx(0.8)
    assert ramp.at(6) == 1.0 and ramp.at(10 ** 6) == 1.0
    assert S.Ramp(0.0, 1.0, steps=0).at(0) == 1.0  # steps 0 jumps at the start of the Action phase
    assert S.Ramp(1.0, 0.0, steps=2).at(1) == pytest.approx(0.5)  # ramps may fall


def test_phases_and_every_ramp_count_from_the_action_phase():
    cfg = S.ScheduleConfig(calibration_steps=3, world_warmup_steps=2, lambda_action=S.Ramp(0, 1, 4),
                           p_joint=S.Ramp(0.2, 0.8, 2), p_sync=S.Ramp(0, 1, 5),
                           p_predicted_world=S.Ramp(0, 1, 1, delay=1))
    phases = [S.phase_of(cfg, step) for step in range(7)]
    assert phases == ["calibration"] * 3 + ["world_warmup"] * 2 + ["action"] * 2
    plans = [S.step_plan(cfg, step) for step in range(12)]
    assert all(p.lambda_action == 0 for p in plans[:5])  # no Action loss before the Action phase
    assert [p.lambda_action for p in plans[5:10]] == pytest.approx([0, 0.25, 0.5, 0.75, 1.0])
    assert [p.p_joint for p in plans[4:8]] == pytest.approx([0.2, 0.2, 0.5, 0.8])
    assert [p.p_sync for p in plans[5:11]] == pytest.approx([0, 0.2, 0.4, 0.6, 0.8, 1.0])
    assert [p.p_predicted_world for p in plans[5:8]] == pytest.approx([0, 0, 1])
    stage2 = S.ScheduleConfig(stage="stage2", calibration_steps=0)
    assert {S.step_plan(stage2, s).phase for s in range(5)} == {"adaptation"}


def test_micro_plans_follow_the_phase_and_the_probabilities():
    cfg = S.ScheduleConfig(calibration_steps=1, world_warmup_steps=1, p_joint=S.Ramp(0.5, 0.5),
                           p_sync=S.Ramp(0.3, 0.3), p_predicted_world=S.Ramp(0.5, 0.5))

    def plan(step, micro, kind):
        return S.micro_plan(cfg, S.step_plan(cfg, step), 7, step, micro, kind, 2, 2)

    assert plan(0, 0, ROBOT).path == S.CODEC_ONLY and plan(0, 1, HUMAN).path == S.CODEC_ONLY
    assert plan(1, 0, ROBOT).path == S.WORLD_ONLY  # robot micro-batches are World-only during the warmup
    assert plan(2, 0, HUMAN).path == S.WORLD_ONLY
    robot = [plan(step, micro, ROBOT) for step in range(2, 1002) for micro in range(2)]
    assert robot == [plan(step, micro, ROBOT) for step in range(2, 1002) for micro in range(2)]  # a function of step
    joint = sum(p.path == S.JOINT for p in robot) / len(robot)
    fixed = [p for p in robot if p.path == S.FIXED]
    assert abs(joint - 0.5) < 0.04
    assert abs(sum(p.predicted for p in fixed) / len(fixed) - 0.5) < 0.05
    assert abs(sum(p.sync_tau for p in robot) / len(robot) - 0.3) < 0.04
    assert {p.name for p in robot} == {"joint", "fixed-clean", "fixed-predicted"}


@pytest.mark.parametrize("fraction,batch", [(0.25, 1), (0.25, 2), (0.25, 3), (0.1, 4), (1.0, 2), (0.0, 2)])
def test_stage2_predicted_fraction_is_exact_over_micro_batches(fraction, batch):
    counts = [S.predicted_count(fraction, m, batch) for m in range(400)]
    assert all(0 <= c <= batch for c in counts)
    assert sum(counts) == round(fraction * 400 * batch)
    cfg = S.ScheduleConfig(stage="stage2", stage2_predicted_fraction=fraction)
    plans = [S.micro_plan(cfg, S.step_plan(cfg, s), 0, s, m, ROBOT, batch, 2) for s in range(200) for m in range(2)]
    assert [p.predicted_samples for p in plans] == counts
    with pytest.raises(ValueError, match="robot micro-batches only"):
        S.micro_plan(cfg, S.step_plan(cfg, 0), 0, 0, 0, HUMAN, batch, 2)


def test_each_path_asks_for_its_objective_and_parts():
    cfg = load_config(TOY, ["data.affordance_optional=true", "schedule.predicted_world_steps=3"])
    assert loss_kwargs(S.MicroPlan(S.CODEC_ONLY), cfg) == {"objective": "calibration"}
    assert loss_kwargs(S.MicroPlan(S.WORLD_ONLY), cfg) == {}
    fixed = loss_kwargs(S.MicroPlan(S.FIXED, sync_tau=True, predicted=True, lambda_action=0.5), cfg)
    assert fixed == {"action_path": "fixed", "sync_tau": True, "lambda_action": 0.5, "condition": "predicted",
                     "predicted_world_steps": 3}
    stage2 = loss_kwargs(S.MicroPlan(S.STAGE2, predicted_samples=1, lambda_action=1.0), cfg)
    assert stage2["objective"] == "adaptation" and stage2["predicted_samples"] == 1 and stage2["fill_affordance"]
    assert parts_pending([S.CODEC_ONLY]) == {"codec"} and parts_pending([S.STAGE2]) == {"action"}
    assert parts_pending([HUMAN]) == PARTS_RUN[S.WORLD_ONLY] and parts_pending([ROBOT]) == PARTS_RUN[S.JOINT]


def test_bad_schedules_are_named():
    with pytest.raises(ConfigError, match="schedule.p_joint"):
        load_config(TOY, ["schedule.p_joint.end=1.5"])
    with pytest.raises(ConfigError, match="valid values: stage1, stage2"):
        load_config(TOY, ["schedule.stage=stage3"])
    with pytest.raises(ConfigError, match="calibrates the afd codec"):
        load_config(TOY, ["model.streams.afd=false", "model.streams.heat=false", "schedule.calibration_steps=2"])
    with pytest.raises(ConfigError, match="valid keys under 'schedule.p_sync'"):
        load_config(TOY, ["schedule.p_sync.finish=1"])
