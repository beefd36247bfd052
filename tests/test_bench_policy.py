"""The policy benchmark's pieces (awam_dist/eval/, run by tools/bench_policy.py): parallel builds, baselines,
report, table, plot.

The whole pipeline at its tiny preset (data with parallel builder parts, both variants through Stage I + II,
open- and closed-loop evaluation, one task) takes about 1.3 minutes on 2 cores and runs in CI (marked slow), so that the
benchmark keeps working between its long runs:
    .venv/bin/python -m pytest -q tests/test_bench_policy.py -k end_to_end
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from awam_dist.config import load_config
from awam_dist.data.targets import peak_distances
from awam_dist.eval import baselines, benchmark, jobs, metrics
from awam_dist.eval import benchmark_runs as runs
from awam_dist.eval import report as bench_report

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))
import bench_policy as bp  # noqa: E402

def test_the_splits_on_the_command_line():
    """dev by default; test scores at least 25 episodes per task; --overfit replays the training placements at the
    builder's seed, every training episode, on the full model."""
    assert bp.parse([]).split == "dev"
    assert bp.parse(["--split", "test"]).eval_episodes == 25
    with pytest.raises(SystemExit):
        bp.parse(["--split", "test", "--eval-episodes", "10"])
    overfit = bp.parse(["--overfit"])
    assert (overfit.split, overfit.eval_seed, overfit.episodes, overfit.eval_episodes, overfit.variants) == (
        "train", 0, 2, 2, ["full"]) and overfit.out.name == "bench-overfit"
    with pytest.raises(SystemExit):
        bp.parse(["--overfit", "--split", "test"])
    with pytest.raises(SystemExit):
        bp.parse(["--overfit", "--first-episode", "3"])
    assert (overfit.human_only_tasks, overfit.human_only_episodes) == ([], 0)  # replays robot placements only


def test_the_test_split_adds_sealed_test_clips_and_scores_its_open_loop_on_them(tmp_path):
    """--split test: the data build adds TEST_CLIP_EPISODES sealed episodes per robot task (OUT/data/test), the open
    loop holds out TEST_CLIPS_PER_EPISODE of each, spread over its clips, into OUT/VARIANT/open_loop-test.json;
    dev holds out the val clips, as before, and builds none."""
    dev, test = bp.parse(["--out", str(tmp_path)]), bp.parse(["--out", str(tmp_path), "--split", "test"])
    assert "--test-episodes" not in runs.build_args(dev) and runs.sealed_units(dev) == 0
    cmd = runs.build_args(test)
    assert cmd[cmd.index("--test-episodes") + 1] == str(runs.TEST_CLIP_EPISODES)
    assert runs.sealed_units(test) == 3 * runs.TEST_CLIP_EPISODES  # button-press-v3 has human clips only
    assert runs.units_total(test) == runs.units_total(dev) + runs.sealed_units(test)
    assert (runs.held_out_split(dev), runs.held_out_split(test)) == ("val", "test")
    assert benchmark.open_loop_path(test, "full") == tmp_path / "full" / "open_loop-test.json"
    assert benchmark.open_loop_path(dev, "full") == tmp_path / "full" / benchmark.OPEN_LOOP
    assert (runs.logs_dir(dev), runs.logs_dir(test)) == (tmp_path / "logs", tmp_path / "logs-test")  # dev's stay
    assert all(log.parent == tmp_path / "logs-test" for _, _, log in runs.build_commands(test))
    clips = [{"meta": {"episode": f"e{e}", "current": c}} for e in range(3) for c in range(7 if e else 2)]
    spread = benchmark.spread_per_episode(clips, 3)
    assert [(s["meta"]["episode"], s["meta"]["current"]) for s in spread] == [
        ("e0", 0), ("e0", 1), ("e1", 0), ("e1", 3), ("e1", 6), ("e2", 0), ("e2", 3), ("e2", 6)]


def test_the_default_recipe_is_the_human_x_affordance_table():
    """The four variants on data where button-press has human clips only and each robot task 20 more human-only
    training placements; the preset's human-only task is dropped where --tasks lacks it or it would be the only one."""
    default = bp.parse([])
    assert default.variants == list(runs.HUMAN_TABLE) and default.tasks == list(runs.TASKS)
    assert (default.human_only_tasks, default.human_only_episodes) == (["button-press-v3"], 20)
    assert "--human-only-tasks" in runs.build_args(default) and "20" in runs.build_args(default)
    cmd = runs.build_args(default)  # the frozen EfficientNet-Lite0 as the video encoder, chosen on dev
    assert cmd[cmd.index("--frame-encoder") + 1] == "efficientnet-lite0"
    assert "--frame-encoder" not in runs.build_args(bp.parse(["--frame-encoder", "none"]))  # the tiny random VAE
    assert "--frame-encoder" not in runs.build_args(bp.parse(["--preset", "tiny"]))
    assert bp.parse(["--tasks", "reach-v3,push-v3"]).human_only_tasks == []
    assert bp.parse(["--tasks", "button-press-v3"]).human_only_tasks == []
    assert bp.parse(["--human-only-tasks", "", "--human-only-episodes", "0"]).human_only_tasks == []
    assert bp.parse(["--human-only-tasks", "reach-v3"]).human_only_tasks == ["reach-v3"]
    with pytest.raises(SystemExit):
        bp.parse(["--tasks", "reach-v3,push-v3", "--human-only-tasks", "button-press-v3"])
    tiny = bp.parse(["--preset", "tiny"])
    assert (tiny.variants, tiny.human_only_tasks, tiny.human_only_episodes) == (["full", "no_affordance"], [], 0)
    assert bp.parse(["--quick"]).variants == list(runs.HUMAN_TABLE)
    assert default.stage2_steps == 2500 and bp.parse(["--stage2-steps", "1000"]).stage2_steps == 1000  # chosen on dev


# ------------------------------------------------------------------ (d) parallel builds, one thread each

def test_the_benchmark_builds_in_parts_with_one_thread_each(tmp_path):
    args = bp.parse(["--out", str(tmp_path), "--jobs", "3"])
    commands = runs.build_commands(args)
    assert [c[c.index("--part") + 1] for c, _, _ in commands] == ["0/3", "1/3", "2/3"]
    for cmd, env, log in commands:
        assert env["OMP_NUM_THREADS"] == env["MKL_NUM_THREADS"] == "1" and "--toy" in cmd
        assert cmd[cmd.index("--out") + 1] == str(tmp_path / "data")
        # episodes long enough that clips' current frames reach the scripted expert's successes (frame 23)
        assert cmd[cmd.index("--frames") + 1] == "40"
    # 2 episodes a shard (the robot-covered and the human-only training placements), 1 held-out unit per task
    assert runs.units_total(args) == 4 * ((args.episodes + args.human_only_episodes) // 2 + 1)


# ------------------------------------------------------------------ the benchmark's pieces

def _clips(n: int, tasks: list[str], rng) -> list[dict]:
    out = []
    for i in range(n):
        task = tasks[i % len(tasks)]
        state = torch.tensor(rng.normal(size=7), dtype=torch.float32)
        action = (state[:3].sum() + tasks.index(task)) * torch.ones(12, 7)
        fields = torch.zeros(12, 16, 16)
        fields[:, 3 + 2 * tasks.index(task), 5] = 1.0
        out.append({"meta": {"task": task, "afd_valid": [True] * 11 + [False]}, "state": state, "action": action,
                    "afd": fields})
    return out


def test_baselines_and_peak_errors(tmp_path):
    rng = np.random.default_rng(0)
    tasks = ["reach-v3", "push-v3"]
    clips = _clips(40, tasks, rng)
    ridge = baselines.Ridge(clips, tasks, lam=1e-6)
    assert metrics.mse(ridge.predict(clips), baselines.actions(clips)) < 1e-6  # the target is linear in (state, task)
    assert np.allclose(ridge.predict_one(clips[0]["state"].numpy(), "reach-v3"), baselines.actions(clips[:1])[0],
                       atol=1e-4)
    # on latents: the target also moves with the history latent's first entry, which the state-only ridge cannot see
    for c in clips:
        c["rgb"] = torch.tensor(rng.normal(size=(2, 3, 2, 2)), dtype=torch.float32)  # [C, slots, h, w]
        c["action"] = c["action"] + 2.0 * c["rgb"][0, 0, 0, 0]
        c["meta"]["episode"] = f"{c['meta']['task']}-{rng.integers(8)}"
    seeing, blind = baselines.Ridge(clips, tasks, history=1), baselines.Ridge(clips, tasks)
    assert seeing.lam in baselines.RIDGE_LAMBDAS and metrics.mse(seeing.predict(clips), baselines.actions(clips)) < 0.05
    assert metrics.mse(blind.predict(clips), baselines.actions(clips)) > 1.0
    one = seeing.predict_one(clips[0]["state"].numpy(), clips[0]["meta"]["task"], clips[0]["rgb"].numpy())
    assert np.allclose(one, seeing.predict(clips[:1])[0])
    # a fit is named by what it reads (the scores' cache key), not by its weights' rounding
    assert baselines.Ridge(clips, tasks, history=1).fit_key == seeing.fit_key
    assert len({seeing.fit_key, blind.fit_key, baselines.Ridge(clips[1:], tasks).fit_key}) == 3
    # kept by its key: a second fit of the same inputs reads the first's weights, another fit makes its own file
    kept = baselines.Ridge(clips, tasks, history=1, cache=tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"{seeing.fit_key}.npz"]
    with np.load(tmp_path / f"{seeing.fit_key}.npz", allow_pickle=False) as saved:
        saved_w = saved["w"].copy()
    np.savez(tmp_path / f"{seeing.fit_key}.npz", lam=np.float64(kept.lam), w=saved_w + 1.0)  # marks the file
    assert np.array_equal(baselines.Ridge(clips, tasks, history=1, cache=tmp_path).w, saved_w + 1.0)
    baselines.Ridge(clips, tasks, cache=tmp_path)
    assert len(list(tmp_path.iterdir())) == 2 and np.allclose(kept.w, seeing.w)
    folds = baselines.episode_folds(clips, 3)
    for name in {c["meta"]["episode"] for c in clips}:  # an episode's clips share one fold
        assert len({f for f, c in zip(folds, clips) if c["meta"]["episode"] == name}) == 1
    # fewer episodes than folds (the tiny preset): the empty folds score nothing, and no penalty is NaN-chosen
    for c in clips:
        c["meta"]["episode"] = f"{c['meta']['task']}-0"
    with np.errstate(all="raise"):
        assert baselines.Ridge(clips, tasks, history=1).lam in baselines.RIDGE_LAMBDAS
        assert baselines.Ridge(clips[:1], tasks[:1]).lam == 1.0  # one episode: nothing to hold out
    means = baselines.task_means(clips, tasks)
    assert means["push-v3"].shape == (12, 7)
    assert metrics.mse(np.stack([means[metrics.task_of(c)] for c in clips]), baselines.actions(clips)) > 0.5
    fields = baselines.mean_fields(clips, tasks)
    # a task only human clips cover has no robot clip: no mean chunk and no mean field for it, and no error
    assert set(baselines.task_means(clips, [*tasks, "button-press-v3"])) == set(tasks)
    assert set(baselines.mean_fields(clips, [*tasks, "button-press-v3"])) == set(tasks)
    assert peak_distances(fields["push-v3"], clips[1]["afd"].numpy(), clips[1]["meta"]["afd_valid"]) == [0.0] * 11
    shifted = np.roll(clips[1]["afd"].numpy(), 4, axis=2)  # 4 px to the right
    assert peak_distances(shifted, clips[1]["afd"].numpy(), [True] * 12) == [4.0] * 12
    # by task: push's fields predicted 4 px off, reach's exactly; the frames without a field are not scored
    predicted = [np.roll(c["afd"].numpy(), 4 * (metrics.task_of(c) == "push-v3"), axis=2) for c in clips]
    scores = metrics.afd_scores(clips, predicted)
    assert scores["afd_peak_error_tasks_px"] == {"reach-v3": 0.0, "push-v3": 4.0}
    assert scores["afd_frames_tasks"] == {"reach-v3": 20 * 11, "push-v3": 20 * 11}
    assert scores["afd_peak_error_px"] == 2.0 and scores["afd_peak_error_median_px"] == 2.0
    assert metrics.afd_scores(clips[:1], predicted[:1])["afd_peak_error_tasks_px"] == {"reach-v3": 0.0}

    class ShiftingCodec(torch.nn.Module):  # the fields themselves as latent; decoding moves them by `shift` px
        def __init__(self, shift):
            super().__init__()
            self.shift, self.scale = shift, torch.nn.Parameter(torch.ones(()))

        def encode(self, fields):
            return fields * self.scale

        def decode(self, latent):
            return torch.roll(latent, self.shift, dims=-1)

    assert metrics.codec_peak_error(ShiftingCodec(0), clips[:3], batch=2) == 0.0
    assert metrics.codec_peak_error(ShiftingCodec(3), clips[:3], batch=2) == 3.0


def test_report_table_and_plot(tmp_path):
    tasks = ["reach-v3", "push-v3"]
    cl_tasks = {t: {"policy": {"rate": 0.5, "successes": 1, "episodes": 2, "closest_cm": 4.0},
                    "scripted": {"rate": 1.0, "successes": 2, "episodes": 2, "closest_cm": 1.0}} for t in tasks}
    overall = {"policy": {"rate": 0.5, "successes": 2, "episodes": 4, "closest_cm": 4.0},
               "scripted": {"rate": 1.0, "successes": 4, "episodes": 4, "closest_cm": 1.0}}
    cl = {v: {"tasks": cl_tasks, "overall": overall, "sampler": {}} for v in runs.VARIANTS}
    cl["ridge"] = {"tasks": {t: {"rate": 0.25} for t in tasks}, "overall": {"rate": 0.25}}
    cl["ridge_latents"] = {"tasks": {t: {"rate": 0.75, "closest_cm": 2.0} for t in tasks},
                           "overall": {"rate": 0.75, "closest_cm": 2.0}}
    ol = {"full": {"train": 0.2, "val": 0.3, "afd_peak_error_px": 2.0, "afd_peak_error_median_px": 1.0,
                   "codec_peak_error_px": 0.5, "afd_peak_error_tasks_px": {"reach-v3": 1.0, "push-v3": 3.0},
                   "afd_frames_tasks": {"reach-v3": 10, "push-v3": 10}},
          "no_affordance": {"train": 0.25, "val": 0.35},
          "ridge": {"train": 0.3, "val": 0.4}, "ridge_latents": {"train": 0.1, "val": 0.15, "lambda": 10.0},
          "task_mean": {"train": 0.5, "val": 0.5, "afd_peak_error_px": 3.0,
                        "afd_peak_error_tasks_px": {"reach-v3": 2.5, "push-v3": 3.5}},
          "zero": {"train": 1.0, "val": 1.0}}
    args = argparse.Namespace(tasks=tasks, preset="tiny", episodes=1, val_episodes=1, frames=20, clips_per_episode=2,
                              eval_episodes=2, eval_seed=1000, split="dev", execute=4, max_frames=60, seed=0,
                              overrides=[], variants=["full", "no_affordance"], jobs=2, threads=None,
                              first_episode=0)
    report = bench_report.make_report(args, ol, cl, 12.0)
    for key, names in {"full": ["val_mse", "afd_peak_error_px", "success", "tasks"],
                       "no_affordance": ["val_mse", "success", "tasks"], "ridge": ["val_mse", "success"],
                       "task_mean": ["val_mse", "afd_peak_error_px"], "scripted": ["success"]}.items():
        assert set(names) <= set(report[key]), key
    assert report["task_list"] == tasks and report["seconds"] == 12.0 and report["full"]["tasks"]["push-v3"] == 0.5
    if (jobs.REPO / ".git").exists():  # a git checkout (CI clones one): the report names its commit
        assert re.fullmatch(r"[0-9a-f]{40}(\+dirty)?", report["commit"]), report["commit"]
    assert report["full"]["success_ci"] == metrics.success_interval(2, 4) and report["ridge"]["success_ci"] is None
    text = bench_report.table(report)
    assert "| 0.50 [0.15, 0.85] " in text and "| 1.00 [0.51, 1.00] " in text  # full, scripted: 2/4 and 4/4
    assert "overfit" not in report and "overfit check" not in text
    overfit = bench_report.make_report(argparse.Namespace(**{**vars(args), "split": "train"}), ol, cl, 12.0)
    assert overfit["overfit"] == {"full": 2, "scripted": 4, "episodes": 4, "ratio": 0.5, "target": 0.9}
    assert "full solved 2 of 4 episodes, the scripted expert 4: 50% of the expert's successes, target 90%: NOT " \
           "reached" in bench_report.table(overfit)
    assert "no_affordance" in text and "0.300" in text and "scripted" in text
    held = [{"meta": {"episode": f"e{i // 3}"}} for i in range(6)]  # --split test: the sealed clips are held out
    sealed = bench_report.make_report(argparse.Namespace(**{**vars(args), "split": "test"}), {**ol, "clips": {
        "val": held}}, cl, 12.0)
    assert sealed["held_out"] == {"split": "test", "clips": 6, "episodes": 2} and report["held_out"]["split"] == "val"
    assert "held-out (open loop): 6 clips of 2 episodes of the test placement split (sealed" in bench_report.table(
        sealed)
    assert "| 2.00 (median 1.0) " in text and "| 3.00 " in text  # the mean field's row has no median here
    assert metrics.peak_summary([1.0, 2.0, 9.0]) == {"afd_peak_error_px": 4.0, "afd_peak_error_median_px": 2.0}
    assert report["full"]["closest_cm"] == 4.0 and report["scripted"]["tasks_closest_cm"]["push-v3"] == 1.0
    assert report["ridge"]["closest_cm"] is None and "closest (cm)" in text  # a ridge row from before the measure
    assert report["ridge_latents"]["lambda"] == 10.0 and report["ridge_latents"]["success"] == 0.75
    assert "| ridge_latents " in text and "0.150" in text
    assert report["full"]["codec_peak_error_px"] == 0.5 and "reconstruction of the held-out fields: 0.50 px" in text
    assert report["full"]["afd_peak_error_tasks_px"]["push-v3"] == 3.0
    assert report["task_mean"]["afd_peak_error_tasks_px"]["reach-v3"] == 2.5
    assert "reach-v3 1.0 / 2.5 (10), push-v3 3.0 / 3.5 (10)" in text
    bench_report.plot(report, tmp_path / "bench.png")
    assert (tmp_path / "bench.png").stat().st_size > 1000
    # with the four variants the picture adds the human x affordance table
    bench_report.plot({**report, "human_table": bench_report.human_table(args, cl)}, tmp_path / "human.png")
    assert (tmp_path / "human.png").stat().st_size > (tmp_path / "bench.png").stat().st_size
    # a lever study trains one variant (--variants full): its report, table and plot leave the other out
    one = bench_report.make_report(argparse.Namespace(**{**vars(args), "variants": ["full"]}), ol, cl, 12.0)
    assert "no_affordance" not in one and "no_affordance" not in bench_report.table(one)
    assert one["full"]["val_mse"] == 0.3
    # the thread count changes a run's rounding, so the report records it: jobs // variants unless --threads says
    assert report["settings"]["training_threads"] == 1 and one["settings"]["training_threads"] == 2
    pinned = bench_report.make_report(argparse.Namespace(**{**vars(args), "variants": ["full"], "threads": 1}), ol, cl,
                                      12.0)
    assert pinned["settings"]["training_threads"] == 1
    bench_report.plot(one, tmp_path / "one.png")
    with pytest.raises(SystemExit):
        bp.parse(["--variants", "full,rgb_only"])


def test_training_commands_give_both_variants_the_same_budget(tmp_path):
    args = bp.parse(["--out", str(tmp_path), "--stage1-steps", "7", "--stage2-steps", "5",
                     "schedule.calibration_steps=3"])
    full, ablated = runs.train_commands(args, "full"), runs.train_commands(args, "no_affordance")
    layer = str(runs.ABLATIONS / "no_affordance.yaml")
    assert layer in ablated[0] and layer in ablated[1] and layer not in full[0]
    # the ablation skips the 3 codec-only updates: both train 4 expert updates in Stage I and 5 in Stage II
    assert runs.steps_of(full[0]) == 7 and runs.config_of(full[0]).schedule.calibration_steps == 3
    assert runs.steps_of(ablated[0]) == 4 and runs.config_of(ablated[0]).schedule.calibration_steps == 0
    for cmds in (full, ablated):
        assert runs.steps_of(cmds[1]) == 5
        assert any(a.startswith("run.init_from=") and a.endswith("stage1") for a in cmds[1])
    layers = [c for i, c in enumerate(ablated[1]) if ablated[1][i - 1] == "--config"]
    assert load_config(layers).train.freeze == ["world"]
    # w/o Human: one robot micro-batch per update, the full run's robot exposure and updates; & Afd: the codec skip too
    for variant, steps in (("no_human", 7), ("no_human_no_affordance", 4)):
        stage1, stage2 = runs.train_commands(args, variant)
        cfg = runs.config_of(stage1)
        assert cfg.data.robot_fraction == 1.0 and cfg.train.grad_accum == 1 and runs.steps_of(stage1) == steps
        assert cfg.model.streams.afd == (variant == "no_human") and runs.steps_of(stage2) == 5
        assert runs.config_of(stage2).model.streams.afd == (variant == "no_human")
    full_cfg = runs.config_of(full[0])
    assert full_cfg.data.robot_fraction * full_cfg.train.grad_accum == 1.0  # one robot micro-batch in the full run too


def test_a_finished_stage_is_not_launched_again(tmp_path):
    """A lever study copies a finished Stage I and overrides a key of Stage II only (``model.loss.action_samples``);
    relaunching Stage I would refuse to resume with the changed model config, so a finished stage is skipped."""
    run = tmp_path / "stage1"
    assert not runs.finished(run, 5)
    final = run / "checkpoints" / "step_00000005"
    final.mkdir(parents=True)
    (final / "model.distcp").write_bytes(b"12345")
    assert not runs.finished(run, 5)  # no complete.json: the save did not finish
    (final / "complete.json").write_text(json.dumps({"files": {"model.distcp": 5}}))
    assert runs.finished(run, 5) and not runs.finished(run, 6)  # a longer run (more steps) is not finished


def test_a_variant_is_scored_again_when_its_checkpoint_or_the_sampler_options_change(tmp_path):
    latest = tmp_path / "full" / "stage2" / "checkpoints" / "latest"
    latest.parent.mkdir(parents=True)
    latest.write_text("step_00000010")
    args = bp.parse(["--out", str(tmp_path)])
    result = runs.task_result(args, "full", "push-v3")
    result.parent.mkdir(parents=True)
    result.write_text(json.dumps({"sampler": {"world_steps": 35, "action_noise": 0.0}, "tasks": {"push-v3": {}},
                                  "seed": 1000, "split": "dev", "episodes_per_task": 10, "execute": 4,
                                  "max_frames": 60}))
    os.utime(latest, (0, 0))  # the evaluation is newer than the checkpoint
    assert runs.evaluated(args, "full", "push-v3") and not runs.evaluated(args, "full", "reach-v3")
    assert list(runs.eval_jobs(args, "full")) == ["full-eval-reach-v3", "full-eval-drawer-open-v3",
                                                 "full-eval-button-press-v3"]
    assert len(runs.eval_jobs(args, "full", every=True)) == 4  # a Stage II still to train scores every task again
    assert runs.evaluated(bp.parse(["--out", str(tmp_path), "--action-noise", "0"]), "full", "push-v3")  # the preset's
    for other in (["--action-noise", "1"], ["--world-steps", "10"], ["--eval-episodes", "6"], ["--eval-seed", "7"],
                  ["--max-frames", "40"], ["--first-episode", "10"]):
        assert not runs.evaluated(bp.parse(["--out", str(tmp_path), *other]), "full", "push-v3"), other
    fresh = runs.eval_command(bp.parse(["--out", str(tmp_path), "--split", "test", "--first-episode", "25"]), "full",
                              "push-v3")
    assert fresh[fresh.index("--first-episode") + 1] == "25" and fresh[fresh.index("--episodes") + 1] == "25"
    test = bp.parse(["--out", str(tmp_path), "--split", "test"])  # test episodes land apart, scored on their own
    assert runs.task_result(test, "full", "push-v3") != result and not runs.evaluated(test, "full", "push-v3")
    os.utime(result, (0, 0))
    os.utime(latest, None)  # a newer checkpoint
    assert not runs.evaluated(args, "full", "push-v3")


def test_run_graph_starts_ready_jobs_by_priority_within_the_slots_and_stops_at_a_failure(tmp_path):
    def job(name: str, seconds: float = 0.0) -> tuple[list[str], dict, Path]:
        code = (f"import time; open({str(tmp_path / 'order')!r}, 'a').write({name + ' '!r}); time.sleep({seconds}); "
                f"open({str(tmp_path / 'order')!r}, 'a').write({'/' + name + ' '!r})")
        return [sys.executable, "-c", code], dict(os.environ), tmp_path / "log.txt"

    # one slot: b waits for a; c is ready first but comes after b in priority, so a, b, c run one after another
    jobs.run_graph({"a": job("a"), "b": job("b"), "c": job("c")}, {"b": ["a"]}, slots=1, poll=0.02)
    assert (tmp_path / "order").read_text().split() == ["a", "/a", "b", "/b", "c", "/c"]
    (tmp_path / "order").unlink()
    # two slots: a long job beside a chain of two short ones; the chain's second waits for its first only
    jobs.run_graph({"long": job("long", 1.0), "s1": job("s1"), "s2": job("s2")}, {"s2": ["s1"]}, slots=2, poll=0.02)
    order = (tmp_path / "order").read_text().split()
    assert order.index("/s1") < order.index("s2") < order.index("/long")
    fail = ([sys.executable, "-c", "raise SystemExit(3)"], dict(os.environ), tmp_path / "fail.txt")
    with pytest.raises(SystemExit, match="failed \\(3\\)"):
        jobs.run_graph({"fail": fail, "next": job("never")}, {"next": ["fail"]}, slots=2, poll=0.02)
    assert "never" not in (tmp_path / "order").read_text()
    with pytest.raises(ValueError, match="unknown"):
        jobs.run_graph({"a": job("a")}, {"a": ["b"]})
    with pytest.raises(ValueError, match="wait for each other"):
        jobs.run_graph({"a": job("a"), "b": job("b")}, {"a": ["b"], "b": ["a"]})


def test_ridge_closed_loops_run_once_per_data_set_and_settings(tmp_path, monkeypatch):
    calls = []

    def score(args, ridge, name):
        calls.append((name, args.eval_seed))
        return {"overall": {"successes": len(calls)}}

    monkeypatch.setattr(benchmark, "ridge_closed_loop", score)
    ridges = {name: argparse.Namespace(fit_key=f"fit{i}") for i, name in enumerate(baselines.RIDGES)}
    (tmp_path / "data").mkdir()
    args = bp.parse(["--out", str(tmp_path)])
    first = benchmark.scored_ridges(args, ridges)
    copy = tmp_path / "copy" / "data"  # a lever study's hard-linked copy of the data set keeps its own scores
    copy.parent.mkdir()
    os.link(tmp_path / "data" / benchmark.RIDGE_SCORES, copy.parent / benchmark.RIDGE_SCORES)
    assert benchmark.scored_ridges(args, ridges) == first and len(calls) == 2  # scored before: not run again
    assert benchmark.scored_ridges(bp.parse(["--out", str(tmp_path), "--eval-seed", "7"]), ridges) != first
    later = bp.parse(["--out", str(tmp_path), "--first-episode", "25"])  # other episodes: scored again
    assert benchmark.ridge_key(later, ridges["ridge"], "ridge") != benchmark.ridge_key(args, ridges["ridge"], "ridge")
    ridges["ridge"].fit_key = "another fit"
    benchmark.scored_ridges(args, ridges)
    assert calls == [("ridge", 1000), ("ridge_latents", 1000), ("ridge", 7), ("ridge_latents", 7), ("ridge", 1000)]
    assert len(json.loads((copy.parent / benchmark.RIDGE_SCORES).read_text())) == 2
    # the key of --first-episode 0 is the one before the option existed: scores kept by earlier runs stay valid
    assert benchmark.ridge_key(args, argparse.Namespace(fit_key="k"), "ridge") == hashlib.sha256(json.dumps(
        ["k", "ridge", list(args.tasks), args.eval_episodes, args.eval_seed, args.split, args.execute,
         args.max_frames, [], benchmark.RIDGE_SCORES_VERSION]).encode()).hexdigest()[:16]


@pytest.mark.slow
def test_end_to_end_tiny(tmp_path):
    report = bp.main(["--out", str(tmp_path), "--preset", "tiny"])
    saved = json.loads((tmp_path / "report.json").read_text())
    # one task: the per-task jobs and their merge are the unit tests' (test_a_variant_is_scored_again..., and
    # tests/test_eval_metaworld.py's merge of reports over tasks); here they run once each, end to end
    assert saved["task_list"] == ["reach-v3"] and (tmp_path / "bench.png").is_file()
    assert report["full"]["val_mse"] >= 0 and 0 <= saved["scripted"]["success"] <= 1
    assert (tmp_path / "full" / "stage2" / "metrics.jsonl").is_file()
    assert json.loads((tmp_path / "data" / "build.json").read_text())["frames"] == saved["settings"]["frames"] == 20
    updates = saved["settings"]["updates"]  # what each scored checkpoint trained, from its runs (tiny preset: 3 + 2)
    assert updates["full"] == {"stage1": 3, "stage2": 2} and updates["no_affordance"]["stage2"] == 2
    scores = json.loads((tmp_path / "data" / benchmark.RIDGE_SCORES).read_text())  # kept for the next run on this data
    assert (sorted(bench_report.rate(r["overall"]) for r in scores.values())
            == sorted(saved[n]["success"] for n in baselines.RIDGES))
    assert (tmp_path / "logs" / "ridges.log").is_file()  # scored beside the training, the report read them
    for variant in ("full", "no_affordance"):  # the tiny preset's variants; a closed loop per task, merged
        assert sorted(p.name for p in (tmp_path / variant / "eval").iterdir()) == ["reach-v3.json"]
        merged = json.loads((tmp_path / variant / "eval.json").read_text())
        assert bench_report.rate(merged["overall"]["policy"]) == saved[variant]["success"]
    for variant in ("full", "no_affordance"):  # each variant's open loop, scored by its own job after its training
        scored = json.loads((tmp_path / variant / benchmark.OPEN_LOOP).read_text())
        assert scored["row"]["val"] == saved[variant]["val_mse"] and scored["key"]["clips"] == {"train": 2, "val": 2}
        assert scored["key"]["checkpoint"] == "step_00000002" and scored["key"]["sampler"]["world_steps"] == 2
        assert scored["key"]["scores"] == benchmark.OPEN_LOOP_SCORES
    assert set(saved["full"]["afd_frames_tasks"]) <= set(saved["task_list"])  # scored per task where fields exist
    tested = saved["open_loop_paired"]["val_mse"]  # the paired tests on the held-out episodes, every predictor's
    assert set(tested) == {"no_affordance", *baselines.RIDGES, "task_mean", "zero"}
    assert all(t["n"] == 1 for t in tested.values()) and "val_episode_mse" not in saved["full"]  # 1 val episode


def test_run_all_runs_chains_in_order_side_by_side_and_stops_at_a_failure(tmp_path):
    def append(name: str, text: str) -> tuple[list[str], dict, Path]:
        code = f"open({str(tmp_path / name)!r}, 'a').write({text!r})"
        return [sys.executable, "-c", code], dict(os.environ), tmp_path / "log.txt"

    jobs.run_all([[append("a", "1"), append("a", "2")], append("b", "x")], poll=0.05)
    assert (tmp_path / "a").read_text() == "12" and (tmp_path / "b").read_text() == "x"
    fail = ([sys.executable, "-c", "raise SystemExit(3)"], dict(os.environ), tmp_path / "fail.txt")
    with pytest.raises(SystemExit, match="failed \\(3\\)"):
        jobs.run_all([[fail, append("c", "never")]], poll=0.05)
    assert not (tmp_path / "c").exists()


def test_baselines_open_loop_scores_the_trivial_answers_on_each_split():
    from awam_dist.eval.open_loop import baselines_open_loop

    rng = np.random.default_rng(1)
    tasks = ["reach-v3", "push-v3"]
    fit, val = _clips(20, tasks, rng), _clips(6, tasks, rng)
    ridge = baselines.Ridge(fit, tasks, lam=1e-6)
    means, fields = baselines.task_means(fit, tasks), baselines.mean_fields(fit, tasks)
    out = baselines_open_loop({"train": fit, "val": val}, {"ridge": ridge}, means, fields)
    y = baselines.actions(val)
    assert out["zero"]["val"] == pytest.approx(float(np.mean(y ** 2)))
    assert out["task_mean"]["val"] == pytest.approx(metrics.mse(np.stack([means[metrics.task_of(c)] for c in val]), y))
    assert out["ridge"]["val"] < 1e-6 < out["task_mean"]["val"] and out["ridge"]["lambda"] == 1e-6
    # the per-task mean field has each task's peak where every clip of that task has it: no error
    assert out["task_mean"]["afd_peak_error_px"] == 0.0 and out["task_mean"]["afd_frames_tasks"] == {"reach-v3": 33,
                                                                                                      "push-v3": 33}


def test_the_human_x_affordance_table_splits_robot_covered_from_human_only_tasks():
    tasks = ["reach-v3", "push-v3", "button-press-v3"]
    wins = {"full": (3, 2, 1), "no_human": (3, 1, 0), "no_human_no_affordance": (2, 1, 0), "no_affordance": (1, 1, 1)}
    cl = {v: {"tasks": {t: {"policy": {"successes": w, "episodes": 4, "rate": w / 4}} for t, w in zip(tasks, counts)}}
          for v, counts in wins.items()}
    args = argparse.Namespace(tasks=tasks, human_only_tasks=["button-press-v3"], human_only_episodes=2)
    table = bench_report.human_table(args, cl)
    assert [r["variant"] for r in table["rows"]] == ["full", "no_human", "no_human_no_affordance", "no_affordance"]
    full = table["rows"][0]
    assert (full["human"], full["affordance"]) == (True, True)
    assert (full["all"]["successes"], full["all"]["episodes"]) == (6, 12)
    assert full["robot_tasks"]["successes"] == 5 and full["human_only_tasks"]["successes"] == 1
    assert full["robot_tasks"]["ci"] == metrics.success_interval(5, 8)
    assert table["rows"][2]["human"] is False and table["rows"][2]["affordance"] is False
    lines = bench_report.human_table_lines(table)
    assert lines[3].startswith("| Full | yes | yes | 6/12 (0.50 [") and "| 1/4 (0.25 [" in lines[3]
    assert lines[5].startswith("| w/o Human & Afd | no | no | 3/12")
    assert full["against_full"] is None and table["rows"][1]["against_full"]["all"] is None  # no episodes kept
    # with the episodes (the first w of each task's 4 solved): Full against each row within each kind of task
    for v, counts in wins.items():
        cl[v]["episodes"] = [{"who": who, "task": t, "episode": i, "split": "dev", "placement": f"{t}{i}",
                              "success": i < w or who == "scripted"}
                             for t, w in zip(tasks, counts) for i in range(4) for who in ("policy", "scripted")]
    rows = {r["variant"]: r["against_full"] for r in bench_report.human_table(args, cl)["rows"]}
    # w/o Human: push's 2nd and button-press's 1st episode only Full solved; w/o Afd: reach's 2nd, 3rd and push's 2nd
    assert {k: (t["a_only"], t["b_only"]) for k, t in rows["no_human"].items()} == {
        "all": (2, 0), "robot_tasks": (1, 0), "human_only_tasks": (1, 0)}
    assert rows["no_affordance"]["robot_tasks"] == metrics.mcnemar_exact([True] * 3 + [False] * 5, [False] * 8)
    assert rows["no_affordance"]["human_only_tasks"]["p"] == 1.0 and rows["no_affordance"]["all"]["n"] == 12
    lines = bench_report.human_table_lines(bench_report.human_table(args, cl))
    assert lines[4].endswith(f"| {rows['no_human']['all']['p']:.2g} / 1 / 1 |") and lines[3].endswith("|  |")
