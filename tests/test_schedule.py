"""The curriculum (awam_dist/train/schedule.py): every ramp and phase at its boundaries, the per-micro-batch
draws, the Stage II split, and the objective each path asks the model for."""

from __future__ import annotations

import pytest

from awam_dist.config import ConfigError, SamplerConfig, load_config
from awam_dist.data.sampler import HUMAN, ROBOT, batch_kinds
from awam_dist.train import schedule as S
from awam_dist.train.step import PARTS_RUN, loss_kwargs, parts_pending
from tests.launch import REPO, TOY

PAPER = REPO / "configs" / "stage1_paper.yaml"
ABLATIONS = REPO / "configs" / "ablations"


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
                     "predicted_world_steps": 3, "predicted_world_shift": 5.0}
    stage2 = loss_kwargs(S.MicroPlan(S.STAGE2, predicted_samples=1, lambda_action=1.0), cfg)
    assert stage2["objective"] == "adaptation" and stage2["predicted_samples"] == 1
    assert not stage2["fill_affordance"]  # no source lacks labels
    assert stage2["refinement"] is None  # schedule.stage2_action_times: independent
    matched = load_config(REPO / "configs" / "stage2_robocasa.yaml", ["schedule.stage2_action_times=inference",
                                                                       "sampler.action_shift=2.0"])
    assert loss_kwargs(S.MicroPlan(S.STAGE2, predicted_samples=1), matched)["refinement"] == (0.25, 2.0)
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
    with pytest.raises(ConfigError, match="valid values: independent, inference"):
        load_config(TOY, ["schedule.stage2_action_times=refine"])
    stage2, inference = REPO / "configs" / "stage2_robocasa.yaml", "schedule.stage2_action_times=inference"
    for wrong in ("sampler.timesteps=separate", "sampler.refine_steps=0"):
        with pytest.raises(ConfigError, match="stage2_action_times: inference"):
            load_config(stage2, [inference, wrong])
    load_config(TOY, [inference, "sampler.refine_steps=0"])  # a Stage II key: Stage I (a lever's overrides) ignores it


def test_predicted_worlds_in_training_are_made_as_inference_makes_them():
    """Stage I's fixed path and Stage II take inference's World schedule unless fewer steps are asked for."""
    default = SamplerConfig()
    for config in (TOY, PAPER, REPO / "configs" / "stage2_robocasa.yaml", REPO / "configs" / "stage1_toy.yaml"):
        cfg = load_config(config)
        assert S.predicted_world_schedule(cfg.schedule, cfg.sampler) == (default.world_steps, default.world_shift)
        for plan in (S.MicroPlan(S.FIXED, predicted=True), S.MicroPlan(S.STAGE2, predicted_samples=1)):
            kwargs = loss_kwargs(plan, cfg)
            assert (kwargs["predicted_world_steps"], kwargs["predicted_world_shift"]) == (35, 5.0)
    cfg = load_config(TOY, ["sampler.world_steps=20", "sampler.world_shift=3.0"])
    assert S.predicted_world_schedule(cfg.schedule, cfg.sampler) == (20, 3.0)
    cheaper = load_config(TOY, ["sampler.world_steps=20", "sampler.world_shift=3.0",
                                "schedule.predicted_world_steps=4"])
    assert S.predicted_world_schedule(cheaper.schedule, cheaper.sampler) == (4, 3.0)  # fewer steps, same shift
    with pytest.raises(ConfigError, match="predicted_world_steps exceeds sampler.world_steps"):
        load_config(TOY, ["schedule.predicted_world_steps=40"])


def test_the_paper_curriculum_warms_the_world_up_by_its_slots_and_emphasises_the_fixed_world_early():
    full = load_config(PAPER)
    assert full.schedule.world_warmup_steps == 7000  # 11 slots: 5 RGB + 3 afd + 3 heat
    for layer in ("no_heat.yaml", "no_scalar_affordance.yaml"):  # 8 slots
        assert load_config([PAPER, ABLATIONS / layer]).schedule.world_warmup_steps == 5000
    start = full.schedule.calibration_steps + full.schedule.world_warmup_steps
    assert S.phase_of(full.schedule, start - 1) == "world_warmup" and S.phase_of(full.schedule, start) == "action"
    p_joint = [S.step_plan(full.schedule, start + t).p_joint for t in (0, 7500, 15000, 20000)]
    assert p_joint == pytest.approx([0.25, 0.575, 0.9, 0.9])  # fixed-World early (p_joint < 0.5), then reduced
    toy = load_config(REPO / "configs" / "stage1_toy.yaml").schedule
    assert toy.p_joint.start < 0.5 < toy.p_joint.end


def _robot_clips_per_update(cfg, steps: int = 200) -> float:
    robot = sum(batch_kinds(cfg.run.seed, s, cfg.train.grad_accum, cfg.data.robot_fraction).count(ROBOT)
                for s in range(steps))
    return robot * cfg.train.micro_batch_size / steps


@pytest.mark.parametrize("base", [PAPER, REPO / "configs" / "stage1_toy.yaml"])
def test_without_human_data_keeps_robot_exposure_and_updates(base):
    full, ablated = load_config(base), load_config([base, ABLATIONS / "no_human_data.yaml"])
    assert ablated.data.robot_fraction == 1.0
    assert (ablated.data.robot_fraction * ablated.train.grad_accum * ablated.train.micro_batch_size
            == full.data.robot_fraction * full.train.grad_accum * full.train.micro_batch_size)
    assert ablated.train.steps == full.train.steps
    assert _robot_clips_per_update(ablated) == _robot_clips_per_update(full) == full.train.micro_batch_size
    assert all(batch_kinds(0, s, ablated.train.grad_accum, 1.0) == [ROBOT] for s in range(50))


def test_the_independent_pipeline_has_no_joint_path_and_follows_the_predicted_world_curriculum():
    cfg = S.ScheduleConfig(p_joint=S.Ramp(0.9, 0.9), p_sync=S.Ramp(0.5, 0.5), p_predicted_world=S.Ramp(0.0, 1.0, 100))
    plans = {step: [S.micro_plan(cfg, S.step_plan(cfg, step), 3, step, m, ROBOT, 2, 2, independent=True)
                    for m in range(2)] for step in range(200)}
    every = [p for ps in plans.values() for p in ps]
    assert {p.path for p in every} == {S.FIXED} and not any(p.sync_tau for p in every)
    late = [p for step in range(100, 200) for p in plans[step]]
    assert all(p.predicted for p in late)  # predicted Worlds once the curriculum says so, not clean targets
    early = [p for step in range(0, 20) for p in plans[step]]
    assert sum(p.predicted for p in early) / len(early) < 0.25
    joint_model = [S.micro_plan(cfg, S.step_plan(cfg, s), 3, s, m, ROBOT, 2, 2) for s in range(200) for m in range(2)]
    assert abs(sum(p.path == S.JOINT for p in joint_model) / len(joint_model) - 0.9) < 0.05


def test_stage2_fills_labels_only_for_sources_without_them():
    source = "{name: lerobot, kind: robot, shards: [x.tar], has_affordance: false}"
    stage2 = REPO / "configs" / "stage2_toy.yaml"
    labelled = load_config(stage2)
    plan = S.MicroPlan(S.STAGE2, predicted_samples=0, lambda_action=1.0)
    assert not loss_kwargs(plan, labelled)["fill_affordance"]
    unlabelled = load_config(stage2, [f"data.sources=[{source}]"])
    assert loss_kwargs(plan, unlabelled)["fill_affordance"]
    assert loss_kwargs(plan, load_config(REPO / "configs" / "stage2_real.yaml"))["fill_affordance"]
    assert not loss_kwargs(plan, load_config(REPO / "configs" / "stage2_robocasa.yaml"))["fill_affordance"]
    with pytest.raises(ConfigError, match="has_affordance: false"):
        load_config(stage2, [f"data.sources=[{source}]", "data.affordance_optional=false"])
    with pytest.raises(ConfigError, match="needs labelled robot data"):
        load_config([REPO / "configs" / "stage2_real.yaml", ABLATIONS / "no_predicted_world_stage2.yaml"])
