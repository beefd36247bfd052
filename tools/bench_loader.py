"""Benchmark: is the shard loader fast enough to feed the toy training step on this machine?

Writes toy webdataset shards (one human and one robot source, 4 shards x 40 samples each,
fixed seed) of the toy model's shapes into a temporary directory, then measures in one process:

1. loader throughput (samples/s) of ``ShardSource.batch``, alternating human and robot
   micro-batches of ``train.micro_batch_size`` (from configs/stage1_toy.yaml), with
   ``num_workers`` 0, 1 and 2: warm-up batches first, then a fixed number of timed batches,
   median of a few repeats;
2. the toy training step's consumption rate (samples/s): a single-process ``FSDP2Engine``
   from configs/stage1_toy.yaml (``dist.device=cpu``) running full optimiser steps (the
   trainer's ``micro_step`` per micro-batch of ``batch_kinds``, then ``optimizer_step``) fed
   from pre-built batches, so data time is excluded;
3. per worker count, the ratio loader rate / consumption rate and the data-wait fraction the
   step would see if the loader ran inline, data time / (data time + step time).

It prints a table and a one-line verdict (target: data wait under 5% of step time).
Loader and step share the machine's cores, so worker numbers depend on the core count.

    .venv/bin/python tools/bench_loader.py
"""

from __future__ import annotations

import statistics
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np
import torch

from awam_dist.config import load_config
from awam_dist.data.sampler import HUMAN, ROBOT, batch_kinds
from awam_dist.data.shards import ShardSource, ShardWriter
from awam_dist.data.synthetic import random_shard_sample
from awam_dist.distributed import env as dist_env
from awam_dist.distributed.engine import FSDP2Engine
from awam_dist.train.trainer import parts_pending

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "stage1_toy.yaml"
SEED = 0
SHARDS, PER_SHARD = 4, 40  # per source: 160 human + 160 robot samples
WORKERS = (0, 1, 2)
WARMUP_BATCHES, TIMED_BATCHES, REPEATS = 6, 40, 3
WARMUP_STEPS, TIMED_STEPS, STEP_REPEATS = 2, 5, 3
TARGET = 0.05


def write_sources(root: Path, m) -> list[dict]:
    sources = []
    for i, (name, kind) in enumerate((("toy_human", HUMAN), ("toy_robot", ROBOT))):
        rng = np.random.default_rng(SEED + i)
        with ShardWriter(root / name / f"{name}-%06d.tar", max_samples=PER_SHARD) as writer:
            for j in range(SHARDS * PER_SHARD):
                writer.write(f"{name}-{j:05d}", random_shard_sample(rng, m, kind))
        sources.append({"name": name, "kind": kind, "shards": str(root / name / "*.tar"), "weight": 1.0})
    return sources


def loader_rate(cfg, model, sources, workers: int, device) -> float:
    """Median samples/s of ShardSource.batch over REPEATS runs of TIMED_BATCHES alternating micro-batches."""
    source = ShardSource(cfg, model, 0, 1, sources, num_workers=workers)
    kinds = (HUMAN, ROBOT)
    try:
        n = 0
        for _ in range(WARMUP_BATCHES):  # starts the workers, fills the shuffle buffers
            source.batch(0, 0, kinds[n % 2], device)
            n += 1
        rates = []
        for _ in range(REPEATS):
            start = time.perf_counter()
            for _ in range(TIMED_BATCHES):
                source.batch(0, 0, kinds[n % 2], device)
                n += 1
            rates.append(TIMED_BATCHES * source.batch_size / (time.perf_counter() - start))
        return statistics.median(rates)
    finally:
        source.close()


def step_rate(cfg, engine, batches: dict, device) -> tuple[float, float]:
    """(median samples/s consumed, median seconds per optimiser step) on pre-built batches."""
    grad_accum = cfg.train.grad_accum

    def one_step(step: int) -> None:
        kinds = batch_kinds(cfg.run.seed, step, grad_accum, cfg.data.robot_fraction)
        for micro, kind in enumerate(kinds):
            batch = dict(batches[kind])
            noise = batch.pop("noise")
            engine.micro_step(batch, 1 / grad_accum, parts_pending(kinds[micro + 1:]), noise=noise)
        engine.optimizer_step()

    step = 0
    for _ in range(WARMUP_STEPS):
        one_step(step)
        step += 1
    times = []
    for _ in range(STEP_REPEATS):
        start = time.perf_counter()
        for _ in range(TIMED_STEPS):
            one_step(step)
            step += 1
        times.append((time.perf_counter() - start) / TIMED_STEPS)
    seconds = statistics.median(times)
    return grad_accum * cfg.train.micro_batch_size / seconds, seconds


def main() -> None:
    torch.manual_seed(SEED)
    # many steps: the LR schedule must not run out during the timed steps
    cfg = load_config(CONFIG, ["dist.device=cpu", "train.steps=1000"])
    env = dist_env.setup(cfg.dist)
    engine = FSDP2Engine(cfg, env)
    model = engine.module
    mbs, grad_accum = cfg.train.micro_batch_size, cfg.train.grad_accum
    with tempfile.TemporaryDirectory(prefix="bench_loader_") as tmp:
        sources = write_sources(Path(tmp), cfg.model)
        size = sum(p.stat().st_size for p in Path(tmp).rglob("*.tar"))
        print(f"toy shards: 2 sources x {SHARDS} shards x {PER_SHARD} samples, {size / 2**20:.1f} MiB; "
              f"micro_batch_size {mbs}, grad_accum {grad_accum}, {torch.get_num_threads()} torch threads")

        loader = {w: loader_rate(cfg, model, sources, w, env.device) for w in WORKERS}

        prebuilt = ShardSource(cfg, model, 0, 1, sources, num_workers=0)
        try:
            batches = {kind: prebuilt.batch(0, 0, kind, env.device) for kind in (HUMAN, ROBOT)}
        finally:
            prebuilt.close()
    consume, step_s = step_rate(cfg, engine, batches, env.device)

    samples_per_step = grad_accum * mbs
    print(f"\ntoy training step: {step_s * 1e3:.1f} ms per optimiser step ({samples_per_step} samples), "
          f"consumes {consume:.1f} samples/s\n")
    print(f"{'num_workers':>11}  {'loader samples/s':>16}  {'loader/step':>11}  {'data ms/step':>12}  "
          f"{'inline data wait':>16}")
    waits = {}
    for w, rate in loader.items():
        data_s = samples_per_step / rate
        waits[w] = data_s / (data_s + step_s)
        print(f"{w:>11}  {rate:>16.1f}  {rate / consume:>10.2f}x  {data_s * 1e3:>12.1f}  {waits[w]:>15.1%}")
    best = min(waits, key=waits.get)
    ok = waits[best] < TARGET
    print(f"\nverdict: {'loader is NOT the bottleneck' if ok else 'loader IS the bottleneck'}: "
          f"best inline data wait {waits[best]:.1%} (num_workers={best}) vs target < {TARGET:.0%} of step time; "
          f"worst {max(waits.values()):.1%}")


if __name__ == "__main__":
    status = 0
    try:
        main()
    except BaseException:  # finish() leaves with os._exit, so print the error first
        traceback.print_exc()
        status = 1
    dist_env.finish(status)
