"""Compare two closed-loop evaluations of the same episodes (a lever study against its baseline), paired.

    python tools/compare_evals.py runs/bench-policy-41/full/eval.json runs/lever-41-noise0/full/eval.json

Each file is a report of tools/eval_metaworld.py (or the benchmark's merged ``OUT/VARIANT/eval.json``). Prints each
one's successes per task with the 95% Wilson interval and the exact McNemar test of B against A on the episodes they
share, matched by task, episode, split and placement (two reports of other episodes are refused: not paired).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from awam_dist.eval.metrics import mcnemar_exact, paired_outcomes, success_interval
from awam_dist.eval.report import policy_runs


def policy_episodes(report: dict, task: str | None = None) -> list[dict]:
    """The policy's episodes (of ``task``)."""
    return [e for e in policy_runs(report["episodes"]) if task in (None, e["task"])]


def rate_text(outcomes: list[bool]) -> str:
    low, high = success_interval(sum(outcomes), len(outcomes))
    return f"{sum(outcomes)}/{len(outcomes)} [{low:.2f}, {high:.2f}]"


def compare(a: dict, b: dict) -> list[str]:
    """Lines of the comparison: per task and overall, A's and B's successes and the McNemar test of B against A."""
    tasks = sorted({e["task"] for e in policy_episodes(a)})
    lines = [f"{'task':<18} {'A':<20} {'B':<20} McNemar (B vs A)"]
    for task in [*tasks, None]:
        x, y = paired_outcomes(policy_episodes(a, task), policy_episodes(b, task))
        test = mcnemar_exact(y, x)
        lines.append(f"{task or 'overall':<18} {rate_text(x):<20} {rate_text(y):<20} p = {test['p']:.3g} "
                     f"(only B: {test['a_only']}, only A: {test['b_only']})")
    return lines


def main(argv=None) -> list[str]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("a", type=Path, help="the baseline's closed-loop report (JSON)")
    p.add_argument("b", type=Path, help="the lever's, on the same episodes")
    args = p.parse_args(argv)
    lines = compare(json.loads(args.a.read_text()), json.loads(args.b.read_text()))
    print("\n".join(lines))
    return lines


if __name__ == "__main__":
    main()
