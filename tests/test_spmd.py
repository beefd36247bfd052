"""The SPMD rule (docs/design.md#the-spmd-rule): every rank runs the same micro-batch kinds, and human micro-batches never
call the Action Expert."""

import inspect
import json
import os
import subprocess
import sys

import pytest

from awam_dist.data.sampler import HUMAN, ROBOT, batch_kinds
from tests.launch import REPO, TOY


def test_kinds_depend_on_nothing_but_seed_step_and_ratio(monkeypatch):
    # By construction: the schedule has no rank argument and no state, so ranks cannot disagree.
    assert list(inspect.signature(batch_kinds).parameters) == ["seed", "step", "grad_accum", "robot_fraction"]
    reference = [batch_kinds(3, s, 2, 0.5) for s in range(50)]
    for rank in ("0", "1", "7"):
        monkeypatch.setenv("RANK", rank)
        assert [batch_kinds(3, s, 2, 0.5) for s in range(50)] == reference


def test_default_ratio_is_one_human_one_robot_per_step():
    for step in range(200):
        assert sorted(batch_kinds(0, step, 2, 0.5)) == [HUMAN, ROBOT]
    # Both orders occur, so the last micro-batch of a step is sometimes a human one.
    assert {tuple(batch_kinds(0, s, 2, 0.5)) for s in range(20)} == {(HUMAN, ROBOT), (ROBOT, HUMAN)}


@pytest.mark.parametrize("grad_accum,fraction", [(3, 1 / 3), (4, 0.25), (1, 0.5), (2, 1.0), (2, 0.0)])
def test_ratio_is_exact_over_windows(grad_accum, fraction):
    steps = 120
    robots = sum(batch_kinds(1, s, grad_accum, fraction).count(ROBOT) for s in range(steps))
    assert robots == round(steps * grad_accum * fraction)
    assert all(len(batch_kinds(1, s, grad_accum, fraction)) == grad_accum for s in range(steps))


@pytest.mark.slow
def test_ranks_agree_and_human_micro_batches_skip_the_action_expert(tmp_path):
    env = {**os.environ, "OUT": str(tmp_path), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=3",
           str(REPO / "tests" / "workers" / "spmd_worker.py"), str(TOY)]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-6000:]
    result = json.loads((tmp_path / "spmd.json").read_text())
    assert result["world_size"] == 3
    records = result["records"]
    kinds = [[r["kind"] for r in rank] for rank in records]
    assert kinds[0] == kinds[1] == kinds[2]
    assert {HUMAN, ROBOT} <= set(kinds[0])
    for rank in records:
        for r in rank:
            assert r["world"] == 1
            assert r["action"] == (1 if r["kind"] == ROBOT else 0), r
    assert all("ranks ran different micro-batch kinds" in g for g in result["guards"]), result["guards"]


def test_four_ranks_agree_on_1000_micro_batches_at_one_to_one(tmp_path):
    env = {**os.environ, "OUT": str(tmp_path), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=4",
           str(REPO / "tests" / "workers" / "kinds_worker.py"), "500", "2", "11"]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-6000:]
    gathered = json.loads((tmp_path / "kinds.json").read_text())
    assert sorted(g["rank"] for g in gathered) == [0, 1, 2, 3]
    sequences = [g["kinds"] for g in gathered]
    assert len(sequences[0]) == 1000 and all(s == sequences[0] for s in sequences)
    robots = sequences[0].count(ROBOT)
    # 1:1 within sampling error (3 sigma of a fair coin over 1,000 draws is 47); the schedule is in fact exact
    assert abs(robots - 500) <= 47 and robots + sequences[0].count(HUMAN) == 1000
