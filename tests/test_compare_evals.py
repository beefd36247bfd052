"""tools/compare_evals.py: two closed-loop reports of the same episodes, paired; reports of other episodes refused."""

from __future__ import annotations

import json

import pytest
from scipy import stats

from tools.compare_evals import compare, main


def report(successes: dict[str, list[bool]], placement: str = "p") -> dict:
    episodes = [{"who": who, "task": task, "episode": i, "split": "dev", "placement": f"{placement}{i}",
                 "success": won if who == "policy" else True}
                for task, wins in successes.items() for i, won in enumerate(wins) for who in ("policy", "scripted")]
    return {"episodes": episodes}


def test_the_lever_is_tested_against_the_baseline_on_the_same_episodes(tmp_path):
    a = report({"reach-v3": [False] * 6 + [True] * 2, "push-v3": [False] * 8})
    b = report({"reach-v3": [True] * 7 + [False], "push-v3": [True] * 3 + [False] * 5})
    lines = compare(a, b)
    assert lines[1].startswith("push-v3") and "0/8" in lines[1] and "3/8" in lines[1]
    # overall: B alone solved 6 + 3 episodes, A alone 1 (reach's last); the exact two-sided binomial test of 9 of 10
    assert lines[-1].startswith("overall") and "2/16" in lines[-1] and "10/16" in lines[-1]
    assert f"p = {stats.binomtest(9, 10, 0.5).pvalue:.3g} (only B: 9, only A: 1)" in lines[-1]
    (tmp_path / "a.json").write_text(json.dumps(a))
    (tmp_path / "b.json").write_text(json.dumps(b))
    assert main([str(tmp_path / "a.json"), str(tmp_path / "b.json")]) == lines


def test_reports_of_other_episodes_are_not_compared():
    a = report({"reach-v3": [True, False]})
    with pytest.raises(ValueError, match="different episodes"):
        compare(a, report({"reach-v3": [True, False]}, placement="elsewhere"))
