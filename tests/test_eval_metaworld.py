"""Closed-loop MetaWorld evaluation through the policy server and client, beside the scripted experts."""

from __future__ import annotations

import json

import pytest


@pytest.mark.slow
def test_eval_runs_the_toy_policy_and_the_scripted_baseline(toy_run, tmp_path):
    from tools.eval_metaworld import main

    out = tmp_path / "eval.json"
    report = main(["--checkpoint", str(toy_run), "--tasks", "reach-v3,button-press-v3", "--episodes", "1",
                   "--out", str(out), "--max-frames", "24", "--execute", "6", "--world-steps", "2",
                   "--action-steps", "2", "--refine-steps", "2"])
    assert json.loads(out.read_text()) == report
    assert set(report["tasks"]) == {"reach-v3", "button-press-v3"}
    for row in [*report["tasks"].values(), report["overall"]]:
        assert set(row) == {"policy", "scripted"} and all(0 <= r["rate"] <= 1 for r in row.values())
    assert report["overall"]["scripted"]["successes"] == 2  # the harness can reach success
    assert report["overall"]["policy"]["episodes"] == 2
    policy_runs = [e for e in report["episodes"] if e["who"] == "policy"]
    # receding horizon: a new chunk every 6 frames until success or the frame limit
    assert all(e["queries"] == (-(-(e["success_frame"] or 24) // 6)) for e in policy_runs)
    with pytest.raises(ValueError, match="unknown MetaWorld task"):
        main(["--checkpoint", str(toy_run), "--tasks", "fly-v3", "--out", str(tmp_path / "x.json")])
