"""awam_dist/eval/metrics.py and the report's statistics: the afd peak error (one definition, shared with training's
validation), Wilson intervals, the exact McNemar test and the Wilcoxon signed-rank test against known values, and the
words the report may use."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import stats

from awam_dist.data.targets import peak_distances
from awam_dist.eval import metrics
from awam_dist.eval import report as bench_report
from awam_dist.train.validation import peak_errors


def test_peak_distances_score_frames_with_a_field_only_and_validation_uses_them():
    target = np.zeros((4, 8, 8))
    target[0, 2, 3] = target[1, 5, 5] = target[3, 0, 0] = 1.0  # frame 2 has no field
    predicted = np.zeros_like(target)
    predicted[0, 2, 6] = predicted[1, 1, 2] = predicted[2, 4, 4] = predicted[3, 0, 0] = 1.0
    assert peak_distances(predicted, target) == [3.0, 5.0, 0.0]  # (0, 3) px, (4, 3) px, exact
    assert peak_distances(predicted, target, [True, False, True, True]) == [3.0, 0.0]
    assert peak_distances(predicted, np.zeros_like(target)) == []
    assert peak_errors(predicted, target, 2) == [4.0, 0.0]  # per slot of 2 frames: means of (3, 5) and (0)


def test_wilson_intervals_match_the_textbook_values():
    low, high = metrics.success_interval(12, 40)
    assert low == pytest.approx(0.1806, abs=1e-3) and high == pytest.approx(0.4537, abs=1e-3)  # the 12/40
    # the closed form of the Wilson score interval
    n, k, z = 25, 20, stats.norm.ppf(0.975)
    p = k / n
    centre, half = (p + z * z / (2 * n)) / (1 + z * z / n), z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (
        1 + z * z / n)
    assert metrics.success_interval(k, n) == pytest.approx([centre - half, centre + half], abs=1e-9)
    assert metrics.success_interval(0, 10)[0] == 0.0 and metrics.success_interval(10, 10)[1] == 1.0
    assert metrics.success_interval(0, 0) is None


def test_exact_mcnemar_counts_discordant_pairs_only():
    a = [True] * 10 + [False] * 5 + [True] * 3
    b = [False] * 10 + [False] * 5 + [True] * 3  # a alone solved 10, b alone none: p = 2 / 2^10
    test = metrics.mcnemar_exact(a, b)
    assert test == {"n": 18, "a_only": 10, "b_only": 0, "p": pytest.approx(2 / 2 ** 10)}
    assert metrics.mcnemar_exact(b, a)["p"] == test["p"]
    # concordant pairs change nothing; 6 against 2 is not significant (p = 0.289)
    six_two = metrics.mcnemar_exact([True] * 6 + [False] * 2 + [True] * 30, [False] * 6 + [True] * 2 + [True] * 30)
    assert six_two["p"] == pytest.approx(0.2890625)
    assert metrics.mcnemar_exact([True, False], [True, False])["p"] == 1.0
    with pytest.raises(ValueError, match="different lengths"):
        metrics.mcnemar_exact([True], [True, False])


def test_paired_outcomes_match_episodes_and_refuse_other_placements():
    a = [{"task": "t", "episode": i, "success": i % 2 == 0} for i in range(4)]
    b = [{"task": "t", "episode": i, "success": i < 2} for i in reversed(range(4))]
    assert metrics.paired_outcomes(a, b) == ([True, False, True, False], [True, True, False, False])
    with pytest.raises(ValueError, match="different episodes"):
        metrics.paired_outcomes(a, b[:3])
    dev = [{**e, "split": "dev", "placement": f"p{e['episode']}"} for e in a]
    test = [{**e, "split": "test", "placement": f"q{e['episode']}"} for e in b]
    with pytest.raises(ValueError, match="different episodes"):  # episode i of dev is not episode i of test
        metrics.paired_outcomes(dev, test)


def _loop(outcomes: list[bool], who: str | None = None) -> dict:
    episodes = [{"task": "reach-v3", "episode": i, "success": ok, **({"who": who} if who else {})}
                for i, ok in enumerate(outcomes)]
    return {"episodes": episodes}


def test_the_report_pairs_full_with_every_policy_and_words_follow_the_p_value():
    full = _loop([True] * 12 + [False] * 8, "policy")
    full["episodes"] += _loop([True] * 20, "scripted")["episodes"]
    cl = {"full": full, "no_affordance": _loop([True] * 10 + [False] * 10, "policy"),
          "ridge": _loop([False] * 20), "ridge_latents": {"tasks": {}}}  # an old ridge row without episodes
    tests = bench_report.paired_tests(cl)
    assert set(tests) == {"no_affordance", "ridge", "scripted"}
    assert (tests["ridge"]["a_only"], tests["ridge"]["b_only"]) == (12, 0) and tests["ridge"]["p"] < 0.05
    assert tests["scripted"]["b_only"] == 8
    assert bench_report.verdict("full", "ridge", tests["ridge"]).startswith("full beats ridge at n = 20")
    assert bench_report.verdict("full", "scripted", tests["scripted"]).startswith("scripted beats full")
    said = bench_report.verdict("full", "no_affordance", tests["no_affordance"])
    assert said.startswith("full and no_affordance are not distinguishable at n = 20") and "beats" not in said


def test_wilcoxon_pairs_errors_item_by_item():
    a = np.linspace(0.1, 1.0, 30)
    b = a + 0.05 + 0.01 * np.sin(np.arange(30))  # b errs more on every item
    test = metrics.wilcoxon_paired(a, b)
    assert (test["n"], test["untied"], test["a_lower"], test["b_lower"], test["lower"]) == (30, 30, 30, 0, "a")
    assert test["p"] == pytest.approx(stats.wilcoxon(a, b).pvalue) and test["p"] < 1e-6
    assert test["median_difference"] == pytest.approx(float(np.median(a - b)))
    same = metrics.wilcoxon_paired(a, a)  # no item tells them apart
    assert (same["p"], same["lower"], same["untied"]) == (1.0, None, 0)
    # the pairing matters: the same values in another order are not distinguishable
    shuffled = metrics.wilcoxon_paired(a, np.random.default_rng(0).permutation(b))
    assert shuffled["p"] > 0.05
    # the direction comes from the signed ranks, not the median: ties put the median at 0 here
    ties = metrics.wilcoxon_paired(np.r_[np.zeros(11), np.zeros(10)], np.r_[np.zeros(11), np.arange(1.0, 11.0)])
    assert ties["median_difference"] == 0.0 and ties["lower"] == "a" and ties["untied"] == 10 and ties["p"] < 0.05
    assert bench_report.error_verdict("full", "x", "error", ties).startswith("full has a lower error than x")
    with pytest.raises(ValueError, match="different shapes"):
        metrics.wilcoxon_paired(a, b[:-1])


def test_open_loop_errors_are_averaged_per_episode_and_paired_by_it():
    samples = [{"meta": {"episode": e}} for e in ("e1", "e1", "e2", "e3", "e3", "e3")]
    predicted, target = np.arange(6.0).reshape(6, 1, 1), np.zeros((6, 1, 1))
    assert metrics.episode_errors(predicted, target, samples) == pytest.approx({"e1": 0.5, "e2": 4.0, "e3": 50 / 3})
    assert metrics.paired_by_key({"e1": 1.0, "e2": 2.0}, {"e2": 5.0, "e1": 4.0}) == ([1.0, 2.0], [4.0, 5.0])
    with pytest.raises(ValueError, match="different episodes"):
        metrics.paired_by_key({"e1": 1.0}, {"e2": 1.0})
    # the afd peak error per episode: the mean over every frame with a field of its clips (frame-weighted)
    target = np.zeros((4, 8, 8))
    target[0, 2, 3] = target[1, 5, 5] = target[3, 0, 0] = 1.0
    predicted = np.zeros_like(target)
    predicted[0, 2, 6] = predicted[1, 1, 2] = predicted[2, 4, 4] = predicted[3, 0, 0] = 1.0  # errors 3, 5, -, 0
    clip = {"afd": torch.from_numpy(target), "meta": {"task": "t", "afd_valid": [True] * 4}}
    clips = [{**clip, "meta": {**clip["meta"], "episode": e}} for e in ("e1", "e1", "e2")] + [{"meta": {"task": "t"}}]
    shifted = predicted.copy()
    shifted[0] = np.roll(predicted[0], 1, axis=1)  # frame 0 now 4 px off
    scores = metrics.afd_scores(clips, [predicted, shifted, predicted, predicted])  # the last clip has no field
    assert scores["afd_episode_errors_px"] == pytest.approx({"e1": (3 + 5 + 0 + 4 + 5 + 0) / 6, "e2": 8 / 3}, abs=1e-4)
    assert scores["afd_frames_tasks"] == {"t": 9}


def test_the_report_tests_open_loop_errors_on_the_same_episodes():
    rng = np.random.default_rng(1)
    names = [f"ep{i}" for i in range(12)]
    clips, frames = rng.uniform(0.1, 1.0, 12), rng.uniform(0, 20, 12)

    def per_episode(values):
        return dict(zip(names, map(float, values)))

    ol = {"full": {"val_episode_mse": per_episode(clips), "afd_episode_errors_px": per_episode(frames)},
          "ridge": {"val_episode_mse": per_episode(clips + 0.2)},  # every episode worse
          "zero": {"val_episode_mse": per_episode(clips + rng.normal(0, 0.01, 12))},  # noise around full's
          "task_mean": {"val_episode_mse": per_episode(clips - 0.1), "afd_episode_errors_px": per_episode(frames + 3)},
          "no_affordance": {"train": 0.1}}  # a row from before per-episode errors: not tested
    tests = bench_report.open_loop_tests(ol)
    assert set(tests["val_mse"]) == {"ridge", "zero", "task_mean"} and set(tests["afd_peak_error"]) == {"task_mean"}
    said = bench_report.error_verdict("full", "ridge", "held-out action MSE", tests["val_mse"]["ridge"])
    assert said.startswith("full has a lower held-out action MSE than ridge at n = 12 episodes")
    said = bench_report.error_verdict("full", "task_mean", "held-out action MSE", tests["val_mse"]["task_mean"])
    assert said.startswith("task_mean has a lower held-out action MSE than full")
    assert "not distinguishable" in bench_report.error_verdict("full", "zero", "held-out action MSE",
                                                               tests["val_mse"]["zero"])
    afd = tests["afd_peak_error"]["task_mean"]
    assert (afd["n"], afd["a_lower"], afd["lower"]) == (12, 12, "a") and afd["p"] < 0.05
