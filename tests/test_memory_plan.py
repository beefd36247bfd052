"""tools/memory_plan.py --world-size: per-GPU bytes of a config per activation-checkpointing mode (meta device)."""

from __future__ import annotations

import re

from tools.memory_plan import config_plan


def test_paper_stage1_plan_fits_without_checkpointing(capsys):
    config_plan(["configs/stage1_paper.yaml"], 64, [], 80.0, 8)
    out = capsys.readouterr().out
    rows = {m: [float(x) for x in re.search(rf"^{m}\s+([\d.\s]+?)\s+(yes|no)$", out, re.M).group(1).split()]
            for m in ("off", "selective", "full")}
    acts = {m: r[4] for m, r in rows.items()}
    assert acts["full"] < acts["selective"] < acts["off"] and rows["off"][5] <= 0.9 * 80  # peak of AC off
    assert "least recompute: off (configured: off)" in out  # the paper config follows the planner
    before, after = (float(re.search(rf"checkpoint {w}:.*?([\d.]+)$", out, re.M).group(1)) for w in ("before", "after"))
    assert after < 0.4 * before
