"""The latent probe (awam_dist/eval/latent_probe.py): latents that carry the target's position locate it on held-out
clips, latents that do not are no better than the mean peak, and two data sets pair clip by clip."""

from __future__ import annotations

import numpy as np
import torch

from awam_dist.eval.latent_probe import compare, probe


def clips(rng, n_episodes: int, informative: bool, task: str = "reach-v3", prefix: str = "e") -> list[dict]:
    out = []
    for e in range(n_episodes):
        row, col = rng.integers(4, 28, size=2)  # the target of this placement
        for c in range(3):
            field = np.zeros((2, 32, 32), np.float32)
            field[0, row, col] = 1.0
            latents = rng.normal(size=(4, 2, 2, 2)).astype(np.float32)
            if informative:  # slot 1 (the current frame's) carries the position linearly, with noise
                latents[0, 1, 0, 0], latents[1, 1, 0, 0] = row / 8 + rng.normal(0, 0.05), col / 8
            out.append({"rgb": torch.from_numpy(latents), "afd": torch.from_numpy(field),
                        "meta": {"task": task, "episode": f"{prefix}{e}", "afd_valid": [True, c != 2],
                                 "source": "robot"}, "__key__": f"{task}-{prefix}{e}-c{c}"})
    return out


def test_probe_finds_what_the_latents_carry():
    rng = np.random.default_rng(0)
    train, val = clips(rng, 30, True), clips(rng, 8, True, prefix="v")
    good = probe(train, val, slot=1)["tasks"]["reach-v3/robot"]
    assert good["probe_px"] < 0.5 < 5 < good["mean_peak_px"]
    assert good["val_clips"] == 24 and good["val_episodes"] == 8
    paired = probe(train, val, slot=1)["against_mean_peak"]
    assert paired["n"] == 8 and paired["a_lower"] == 8 and paired["p"] < 0.01  # one item per episode
    rng = np.random.default_rng(0)
    blind = probe(clips(rng, 30, False), clips(rng, 8, False, prefix="v"), slot=1)
    noise = blind["tasks"]["reach-v3/robot"]
    assert noise["probe_px"] > 0.8 * noise["mean_peak_px"]  # nothing to find: about the mean peak's error
    assert probe(train, val, slot=0)["tasks"]["reach-v3/robot"]["probe_px"] > 3  # the other slot carries nothing


def test_two_data_sets_pair_by_clip():
    rng = np.random.default_rng(1)
    train, val = clips(rng, 30, True), clips(rng, 8, True, prefix="v")
    informative = probe(train, val, slot=1)
    blind = probe([{**s, "rgb": torch.randn_like(s["rgb"])} for s in train],
                  [{**s, "rgb": torch.randn_like(s["rgb"])} for s in val], slot=1)
    test = compare(informative, blind)
    assert test["n"] == 8 and test["lower"] == "a" and test["p"] < 0.01
    assert compare(informative, informative)["p"] == 1.0
