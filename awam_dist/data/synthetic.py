"""A deterministic synthetic source of correctly shaped human and robot micro-batches.

It stands in for the webdataset pipeline until shards exist, and keeps the property the
engine's tests need: every sample is a pure function of (seed, step, micro-batch, global
sample index), where rank r of a run with micro-batch size m holds global indices
r m .. r m + m - 1. Two ranks with m = 1 therefore see exactly the samples one rank with
m = 2 sees, and the same holds for the per-sample noise draws (:func:`sample_noise`).

Samples are drawn around a few fixed prototype clips (a prototype plus 10% noise), so the
model has something to learn and its losses fall. The samples are a function of the step,
so the source needs no state to resume; it still keeps the interface a shard reader needs
(``state_dict``: the number of micro-batches served, restored on resume; ``restart(step)``
for a different world size). :func:`random_shard_sample` makes random samples in the shard
format, for the shard tests and the loader benchmark.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from awam_dist.config import Config, ModelConfig
from awam_dist.data.sampler import HUMAN, ROBOT
from awam_dist.data.schema import sample_spec
from awam_dist.seeding import stable_seed
from awam_dist.shapes import clip_frames, sample_shapes

PROTOTYPES = 4


class SyntheticSource:
    def __init__(self, cfg: Config, model, rank: int, world_size: int):
        self.cfg, self.model = cfg, model
        self.rank, self.world_size = rank, world_size
        self.batch_size = cfg.train.micro_batch_size
        self.cursor = 0  # micro-batches served
        self.wait_s = 0.0  # time spent making batches (this source is its own loader)
        g = torch.Generator().manual_seed(stable_seed(cfg.run.seed, "prototypes"))
        self.prototypes = [self._random_sample(g, robot=True) for _ in range(PROTOTYPES)]

    def _random_sample(self, g: torch.Generator, robot: bool) -> dict:
        m = self.cfg.model
        shapes = sample_shapes(m)
        sample = {
            "rgb": torch.randn(*shapes["clip"], generator=g),
            "text": torch.randn(self.cfg.data.text_tokens, *shapes["text"], generator=g),
        }
        if m.streams.afd:
            sample["afd"] = torch.rand(*shapes["fields"], generator=g)
        if m.streams.heat:
            sample["heat"] = torch.randn(*shapes["heat"], generator=g)
        if robot and m.action.enabled:
            sample["action"] = torch.randn(*shapes["action"], generator=g).clamp(-1, 1)
            sample["state"] = torch.randn(*shapes["state"], generator=g)
        return sample

    def sample(self, step: int, micro: int, index: int, kind: str) -> dict:
        """Global sample ``index`` of micro-batch ``micro`` of step ``step``."""
        g = torch.Generator().manual_seed(stable_seed(self.cfg.run.seed, "sample", step, micro, index))
        proto = self.prototypes[int(torch.randint(PROTOTYPES, (), generator=g))]
        jitter = self._random_sample(g, robot=kind == ROBOT)
        sample = {k: proto[k] + 0.1 * v for k, v in jitter.items()}
        if "afd" in sample:
            sample["afd"] = sample["afd"].clamp(0, 1)
        return sample

    def prefetch(self, step: int, micro: int, kind: str, device: torch.device) -> None:
        """Nothing to read ahead: a batch is computed when asked for."""

    def batch(self, step: int, micro: int, kind: str, device: torch.device) -> dict:
        """This rank's micro-batch: collated samples plus 'text_mask' and the per-sample 'noise' draws."""
        start = time.perf_counter()
        first = self.rank * self.batch_size
        indices = range(first, first + self.batch_size)
        samples = [self.sample(step, micro, i, kind) for i in indices]
        batch = {k: torch.stack([s[k] for s in samples]).to(device) for k in samples[0]}
        batch["text_mask"] = torch.ones(batch["text"].shape[:2], dtype=torch.bool, device=device)
        self.wait_s += time.perf_counter() - start
        batch["noise"] = sample_noise(self.model, self.cfg.run.seed, step, micro, indices, device)
        self.cursor += 1
        return batch

    bad_samples = 0  # generated samples are never bad

    def close(self) -> None:
        """Nothing to release (a shard source stops its workers here)."""

    def state_dict(self) -> dict:
        return {"cursor": self.cursor, "rank": self.rank, "world_size": self.world_size}

    def load_state_dict(self, state: dict) -> None:
        self.cursor = int(state["cursor"])

    def restart(self, step: int) -> None:
        """Position after ``step`` optimiser steps (used when the world size changed)."""
        self.cursor = step * self.cfg.train.grad_accum


def sample_noise(model, seed: int, step: int, micro: int, indices, device) -> dict:
    """Per-sample loss draws of ``model.draw_noise`` (the AffordanceWAM's), seeded by the global sample index."""
    draws = [model.draw_noise(1, torch.Generator().manual_seed(stable_seed(seed, "noise", step, micro, i)))
             for i in indices]
    return {k: torch.cat([d[k] for d in draws]).to(device) for k in draws[0]}


def random_shard_sample(rng: np.random.Generator, cfg: ModelConfig, kind: str, dataset: str = "toy",
                        afd_dtype=np.uint8, text_len: int | None = None) -> dict:
    """A random sample in the shard format (data/schema.py) of ``cfg``'s shapes, for tests and benchmarks."""
    shapes = {spec.name: spec.shape for spec in sample_spec(cfg, kind)}
    sample = {
        "meta": {"source": kind, "dataset": dataset, "embodiment": "human" if kind == HUMAN else "sawyer",
                 "instruction": "push the puck to the goal", "fps": 10, "frames": list(range(clip_frames(cfg)))},
        "rgb": rng.standard_normal(shapes["rgb"]).astype(np.float16),
    }
    if "heat" in shapes:
        sample["heat"] = rng.standard_normal(shapes["heat"]).astype(np.float32)
    if "afd" in shapes:
        sample["afd"] = (rng.integers(0, 256, shapes["afd"], dtype=np.uint8) if afd_dtype == np.uint8
                         else rng.random(shapes["afd"]).astype(np.float16))
    text_shape = (text_len or int(rng.integers(1, 9)), shapes["text"][1])
    sample["text"] = rng.standard_normal(text_shape).astype(np.float16)
    if "action" in shapes:
        sample["state"] = rng.standard_normal(shapes["state"])  # float64, as raw robot logs often are
        sample["action"] = rng.standard_normal(shapes["action"]).astype(np.float32)
    return sample
