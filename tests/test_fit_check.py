"""The overfit check's diagnosis (awam_dist/eval/fit_check.py, tools/fit_check.py) on the toy Stage I run."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from awam_dist.eval.fit_check import CONDITIONS, NOISE_LEVELS, probe
from awam_dist.infer.policy import model_from_params, read_checkpoint

FAST = ["--world-steps", "2", "--action-steps", "4", "--refine-steps", "1"]


@pytest.mark.slow
def test_fit_check_reports_every_condition_and_a_probe_that_fits_the_clips(toy_run, tmp_path):
    from tools.fit_check import main

    report = main([str(toy_run), "--out", str(tmp_path), "--clips", "4", "--batch", "2", "--probe-steps", "200",
                   "--probe-lr", "3e-3", *FAST])
    saved = json.loads((tmp_path / "fit_check.json").read_text())
    assert saved["clips"] == report["clips"] == 4 and (tmp_path / "fit_check.png").stat().st_size > 10_000
    for row in (saved["trained"], saved["probe"]):
        assert all(np.isfinite(row[c]) and row[c] >= 0 for c in CONDITIONS)
        assert list(row["denoising"]) == [str(t) for t in NOISE_LEVELS]
    # near the data end the implied clean chunk is nearly the noisy input itself: its error grows with the noise
    trained = list(saved["trained"]["denoising"].values())
    assert trained[0] < trained[-1]
    # 200 updates on 4 clips (a 2-update toy run is far from fitting them) lower the loss and the chunk error on the
    # clean World: the probe trains what it measures
    probed = saved["probe"]
    assert probed["loss_last_50"] < probed["loss_first_50"]
    assert probed["clean_world_mean"] < 0.8 * saved["trained"]["clean_world_mean"]


@pytest.mark.slow
def test_the_probe_trains_a_copy(toy_run, toy_data):
    from awam_dist.data.shards import read_samples

    cfg, params = read_checkpoint(toy_run)
    model = model_from_params(cfg, params)
    samples = read_samples(list(cfg.data.sources), "robot", cfg.model, 2, list(cfg.data.stats))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    probed, losses = probe(model, samples, steps=3, batch=2)
    assert len(losses) == 3
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    assert any(not torch.equal(before[k], v) for k, v in probed.state_dict().items() if k.startswith("action."))
    assert all(torch.equal(before[k], v) for k, v in probed.state_dict().items() if not k.startswith("action."))
