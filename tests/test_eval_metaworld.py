"""Closed-loop MetaWorld evaluation through the policy server and client, beside the scripted experts: with a server
started in-process, and with --server driving one that runs elsewhere."""

from __future__ import annotations

import json

import pytest

FAST = ["--world-steps", "2", "--action-steps", "2", "--refine-steps", "2"]
EPISODES = ["--tasks", "reach-v3,button-press-v3", "--episodes", "1", "--max-frames", "24", "--execute", "6"]


@pytest.mark.slow
def test_eval_runs_the_toy_policy_and_the_scripted_baseline(toy_run, tmp_path):
    from tools.eval_metaworld import main

    out = tmp_path / "eval.json"
    report = main(["--checkpoint", str(toy_run), "--out", str(out), *EPISODES, *FAST])
    assert json.loads(out.read_text()) == report
    assert set(report["tasks"]) == {"reach-v3", "button-press-v3"}
    for row in [*report["tasks"].values(), report["overall"]]:
        assert set(row) == {"policy", "scripted"} and all(0 <= r["rate"] <= 1 for r in row.values())
    assert report["overall"]["scripted"]["successes"] == 2  # the harness can reach success
    assert report["overall"]["policy"]["episodes"] == 2
    assert report["sampler"]["world_steps"] == 2 and report["policy"]["step"] == 2 and report["server"] is None
    policy_runs = [e for e in report["episodes"] if e["who"] == "policy"]
    # receding horizon: a new chunk every 6 frames until success or the frame limit
    assert all(e["queries"] == (-(-(e["success_frame"] or 24) // 6)) for e in policy_runs)
    with pytest.raises(ValueError, match="unknown MetaWorld task"):
        main(["--checkpoint", str(toy_run), "--tasks", "fly-v3", "--out", str(tmp_path / "x.json")])

    # The same policy served elsewhere: --server needs no checkpoint; shapes and sampler come from the metadata.
    from awam_dist.infer.policy import load_policy
    from awam_dist.infer.sampler import SamplerConfig
    from awam_dist.infer.server import PolicyServer, policy_handler

    policy = load_policy(toy_run, sampler=SamplerConfig(world_steps=2, action_steps=2, refine_steps=2))
    with PolicyServer(policy_handler(policy), metadata=policy.metadata()) as server:
        remote = main(["--server", server.url, "--out", str(tmp_path / "remote.json"), *EPISODES[2:],
                       "--tasks", "reach-v3"])
        with pytest.raises(SystemExit):  # sampler options belong to the server
            main(["--server", server.url, "--out", str(tmp_path / "x.json"), *EPISODES, *FAST])
        later = main(["--server", server.url, "--out", str(tmp_path / "later.json"), *EPISODES[2:], "--tasks",
                      "reach-v3", "--first-episode", "1"])  # the next episode: its own placement and sampler seed
    assert [e["episode"] for e in later["episodes"]] == [1, 1] and later["first_episode"] == 1
    assert later["episodes"][0]["placement"] != remote["episodes"][0]["placement"]
    assert remote["server"] == server.url and remote["checkpoint"] is None
    assert remote["frames"] == report["frames"] == [5, 64, 64] and remote["sampler"] == report["sampler"]
    # the same actions, so the same episodes
    assert remote["episodes"] == [e for e in report["episodes"] if e["task"] == "reach-v3"]
    # one run per task, merged, is the run over both tasks (what the policy benchmark runs in parallel)
    from awam_dist.eval.metaworld_loop import merge_reports

    with PolicyServer(policy_handler(policy), metadata=policy.metadata()) as server:
        other = main(["--server", server.url, "--out", str(tmp_path / "other.json"), *EPISODES[2:],
                      "--tasks", "button-press-v3"])
    merged = merge_reports([remote, other])
    assert {k: merged[k] for k in ("tasks", "overall", "episodes")} == {k: report[k] for k in
                                                                        ("tasks", "overall", "episodes")}
    with pytest.raises(ValueError, match="overlapping"):
        merge_reports([remote, remote])
    with PolicyServer(policy_handler(policy)) as bare, pytest.raises(SystemExit, match="no frames_shape"):
        main(["--server", bare.url, "--out", str(tmp_path / "x.json"), *EPISODES])
    with pytest.raises(SystemExit):
        main(["--server", server.url, "--checkpoint", str(toy_run), "--out", str(tmp_path / "x.json")])


def test_closest_approach_tells_a_policy_that_reaches_from_one_that_stays():
    import numpy as np

    from awam_dist.data.sources.metaworld import RecordSettings
    from awam_dist.eval.metaworld_loop import rates, run_episode

    settings = RecordSettings(height=32, width=32)
    expert = run_episode("reach-v3", 0, 1000, None, settings, 5, 40, 4)
    still = run_episode("reach-v3", 0, 1000, lambda frames, instruction, state: np.zeros((12, 7)), settings, 5, 40, 4)
    # reach-v3 succeeds within 5 cm of the goal; holding still keeps the starting distance (the same placement)
    assert expert["success"] and expert["closest_cm"] < 5.0
    assert not still["success"] and still["closest_cm"] > 2 * expert["closest_cm"] and still["closest_cm"] > 5.0
    assert rates([expert, still])["closest_cm"] == round((expert["closest_cm"] + still["closest_cm"]) / 2, 2)
