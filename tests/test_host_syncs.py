"""Steps without host syncs (issue 14): the loss terms, the gradient norm and the skip stay on the device and are read
once per ``log.every`` steps; the fused AdamW over local shards applies or skips an update without a host read,
exactly as torch's AdamW."""

from __future__ import annotations

import pytest
import torch

from awam_dist.distributed.optim import fused_step_local
from awam_dist.train.metrics import HostReads, read_values
from tests.launch import computed, launch, metrics

STEPS = ("train.steps=6", "checkpoint.every=6", "optim.warmup_steps=0", "dist.param_dtype=fp32",
         "train.micro_batch_size=1")
COUNT = {"AWAM_COUNT_HOST_READS": "1"}


def _params(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return [torch.nn.Parameter(torch.randn(6, 5, generator=g)), torch.nn.Parameter(torch.randn(5, generator=g)),
            torch.nn.Parameter(torch.randn(3, generator=g))]


def test_fused_step_over_local_tensors_is_torchs_adamw_and_a_skip_changes_nothing():
    ours, theirs = _params(), _params()
    kwargs = {"lr": 1e-2, "betas": (0.9, 0.95), "eps": 1e-8, "fused": True}
    a = torch.optim.AdamW([{"params": ours[:2], "weight_decay": 0.1}, {"params": ours[2:], "weight_decay": 0.0}],
                          **kwargs)
    b = torch.optim.AdamW([{"params": theirs[:2], "weight_decay": 0.1}, {"params": theirs[2:], "weight_decay": 0.0}],
                          **kwargs)
    g = torch.Generator().manual_seed(1)
    for step in range(5):
        grads = [torch.randn(p.shape, generator=g) for p in ours]
        skip = step == 2
        for p, q, grad in zip(ours, theirs, grads):
            p.grad, q.grad = grad.clone(), grad.clone()
        if step == 3:
            ours[2].grad = theirs[2].grad = None  # a parameter without a gradient is left as it is
        before = [(p.detach().clone(), {k: v.clone() for k, v in a.state[p].items()}) for p in ours]
        with HostReads() as reads:
            fused_step_local(a, torch.tensor(float(skip)))
        assert reads.count == 0
        if skip:
            for p, (value, state) in zip(ours, before):
                assert torch.equal(p, value) and all(torch.equal(a.state[p][k], v) for k, v in state.items())
        else:
            b.step()
        for p, q in zip(ours, theirs):
            assert torch.equal(p, q) and torch.equal(a.state[p]["exp_avg_sq"], b.state[q]["exp_avg_sq"])
            assert torch.equal(a.state[p]["step"], b.state[q]["step"])


def test_read_values_reads_tensors_and_passes_numbers():
    values = read_values([torch.tensor([1.0, 2.0]), 3.5, torch.tensor(True), torch.tensor(4)])
    assert values == [[1.0, 2.0], 3.5, [1.0], [4.0]]


@pytest.mark.slow
def test_a_step_reads_nothing_on_the_host_and_log_every_keeps_every_row(tmp_path):
    launch(1, tmp_path / "every1", *STEPS, env=COUNT)
    launch(1, tmp_path / "every4", *STEPS, "log.every=4", env=COUNT)
    launch(1, tmp_path / "foreach", *STEPS, "optim.implementation=foreach", env=COUNT)
    one, four, foreach = (metrics(tmp_path / name) for name in ("every1", "every4", "foreach"))
    assert [r["step"] for r in four] == list(range(1, 7))  # a row per step, written at the reads (4 and 6)
    assert all(r["host_reads"] == 0 for r in one + four)  # forward, backward, reduction, clip, AdamW, skip
    # The counter counts: foreach AdamW needs the skip flag on the host (and reads its CPU step counts).
    assert all(r["host_reads"] >= 1 for r in foreach)
    assert computed(one) == computed(four)
    assert [r["loss"] for r in one] == pytest.approx([r["loss"] for r in foreach], rel=1e-5)


@pytest.mark.slow
def test_non_finite_steps_stop_the_run_at_the_read_with_log_every(tmp_path):
    proc = launch(1, tmp_path, *STEPS, "optim.lr=1e30", "train.max_skipped_in_row=2", "log.every=3", check=False)
    assert proc.returncode != 0 and "2 steps in a row had a non-finite loss or gradient" in proc.stderr
    log = metrics(tmp_path)
    assert [r["skipped"] for r in log][-2:] == [True, True] and log[-1]["skipped_steps"] == 2
