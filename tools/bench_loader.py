"""Benchmark: the shard loader before and after batches were collated in the workers, in one invocation.

Writes webdataset shards (one human and one robot source, fixed seed; toy shapes from
configs/model/toy.yaml, or with ``--paper`` the paper's shapes from configs/model/awam_5b.yaml
with 64 text tokens) into a temporary directory, then measures ``ShardSource.batch``,
alternating human and robot micro-batches, for each worker count, twice in fresh processes:

- **before**: the loader of git revision ``--before`` (default ``BEFORE``: samples decoded to
  float32 in the workers and sent one by one, collated in the main process), exported with
  ``git archive`` and put first on the child's PYTHONPATH;
- **after**: the loader of this checkout (micro-batches collated in the workers), once as a CPU
  run uses it (decoded to float32 in the workers) and once ``compact`` as a CUDA run does
  (uint8/fp16 until ``DeviceCopy.take``, which here converts on the CPU).

The timing code is this file's ``measure``, the same for both (it uses only the interface the
two revisions share). Per run: samples/s (median of repeats) and the main process's CPU time
per micro-batch (``time.process_time``, all of its threads; the workers are other processes).
Loader and main process share this machine's cores, so absolute numbers depend on the core count.

    awam-bench-loader                 # or: python tools/bench_loader.py [--paper] [--workers 0 2]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tools.ranks import export_revision

REPO = Path(__file__).resolve().parents[1]
BEFORE = "d666969"  # the last revision with the per-sample loader (the parent of cab56f1)
SEED = 0
WARMUP_BATCHES, TIMED_BATCHES, REPEATS = 6, 40, 3


def write_sources(root: Path, model_config: Path, overrides: list[str], shards: int, per_shard: int,
                  text_len: int | None) -> list[dict]:
    import numpy as np

    from awam_dist.config import load_config
    from awam_dist.data.sampler import HUMAN, ROBOT
    from awam_dist.data.shard_format import ShardWriter
    from awam_dist.data.synthetic import random_shard_sample

    m = load_config(model_config, overrides).model
    sources = []
    for i, (name, kind) in enumerate((("bench_human", HUMAN), ("bench_robot", ROBOT))):
        rng = np.random.default_rng(SEED + i)
        with ShardWriter(root / name / f"{name}-%06d.tar", max_samples=per_shard) as writer:
            for j in range(shards * per_shard):
                writer.write(f"{name}-{j:05d}", random_shard_sample(rng, m, kind, text_len=text_len))
        sources.append({"name": name, "kind": kind, "shards": str(root / name / "*.tar"), "weight": 1.0})
    return sources


def measure(spec: dict) -> dict:
    """In a child process: samples/s and main-process CPU ms per micro-batch of ShardSource.batch per worker count."""
    import torch

    import awam_dist
    from awam_dist.config import load_config
    from awam_dist.data.shards import ShardSource
    from awam_dist.model.awam import AffordanceWAM

    torch.manual_seed(SEED)
    torch.set_num_threads(1)  # as the tests' ranks run; small ops on a shared machine's busy cores are erratic
    cfg = load_config(Path(spec["root"]) / spec["config"], spec["overrides"])
    with torch.device("meta"):  # draw_noise needs the model's shapes only
        model = AffordanceWAM(cfg.model)
    kinds = ("human", "robot")
    device = torch.device("cpu")
    results = {"awam_dist": str(Path(awam_dist.__file__).parent), "workers": {}}
    for workers in spec["workers"]:
        options = {"compact": spec["compact"]} if "compact" in spec else {}  # the 'before' loader has no option
        source = ShardSource(cfg, model, 0, 1, spec["sources"], num_workers=workers, **options)
        try:
            n = 0
            for _ in range(WARMUP_BATCHES):  # starts the workers, fills the shuffle buffers
                source.batch(0, 0, kinds[n % 2], device)
                n += 1
            rates, cpu = [], []
            for _ in range(REPEATS):
                wall, used = time.perf_counter(), time.process_time()
                for _ in range(spec["batches"]):
                    source.batch(0, 0, kinds[n % 2], device)
                    n += 1
                rates.append(spec["batches"] * source.batch_size / (time.perf_counter() - wall))
                cpu.append((time.process_time() - used) / spec["batches"])
        finally:
            source.close()
        results["workers"][str(workers)] = {"samples_per_s": statistics.median(rates),
                                            "cpu_ms_per_batch": 1e3 * statistics.median(cpu)}
    return results


def run_child(spec: dict, root: Path) -> dict:
    """``measure`` in a fresh process that imports awam_dist (and reads configs) from ``root``."""
    env = dict(os.environ)
    if root != REPO:  # the child runs this file by path, so its sys.path starts with tools/, then PYTHONPATH
        env["PYTHONPATH"] = os.pathsep.join([str(root), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--measure",
                           json.dumps({**spec, "root": str(root)})], cwd=root, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"benchmark child failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--before", default=BEFORE, help="git revision of the 'before' loader (default %(default)s)")
    parser.add_argument("--paper", action="store_true", help="paper-size samples (256 x 320 fields, 48-channel latents)")
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 2], help="DataLoader worker counts")
    parser.add_argument("--batches", type=int, default=TIMED_BATCHES, help="timed micro-batches per repeat")
    parser.add_argument("--measure", help=argparse.SUPPRESS)  # child mode: a JSON spec
    args = parser.parse_args(argv)
    if args.measure:
        print(json.dumps(measure(json.loads(args.measure))))
        return

    if args.paper:
        config, shards, per_shard, text_len, mbs = "configs/model/awam_5b.yaml", 2, 8, 64, 2
    else:
        config, shards, per_shard, text_len, mbs = "configs/stage1_toy.yaml", 4, 40, None, None
    overrides = [f"train.micro_batch_size={mbs}"] if mbs else []
    with tempfile.TemporaryDirectory(prefix="bench_loader_") as tmp:
        tmp = Path(tmp)
        sources = write_sources(tmp / "shards", REPO / config, overrides, shards, per_shard, text_len)
        size = sum(p.stat().st_size for p in (tmp / "shards").rglob("*.tar"))
        spec = {"config": config, "overrides": overrides, "sources": sources, "workers": args.workers,
                "batches": args.batches}
        old = export_revision(args.before, tmp / "before")
        before = run_child(spec, old)
        after = run_child({**spec, "compact": False}, REPO)
        compact = run_child({**spec, "compact": True}, REPO)
    assert before["awam_dist"].startswith(str(tmp)) and not after["awam_dist"].startswith(str(tmp))
    from awam_dist.config import load_config

    batch = load_config(REPO / config, overrides).train.micro_batch_size
    print(f"{'paper' if args.paper else 'toy'} shapes: 2 sources x {shards} shards x {per_shard} samples, "
          f"{size / 2**20:.1f} MiB; micro_batch_size {batch}; before = {args.before}, after = this checkout; "
          f"{os.cpu_count()} cores")
    print("after: a CPU run's loader (float32 batches from the workers); after, compact: a CUDA run's host side "
          "(uint8/fp16 batches, made float32 by DeviceCopy.take, here on the CPU)")
    print(f"\n{'':>11}  {'samples/s':^32}  {'main-process CPU ms per micro-batch':^38}")
    print(f"{'num_workers':>11}  {'before':>8}  {'after':>8}  {'compact':>8}  {'x':>5}  "
          f"{'before':>8}  {'after':>8}  {'compact':>8}  {'x':>5}")
    for w in map(str, args.workers):
        b, a, c = before["workers"][w], after["workers"][w], compact["workers"][w]
        print(f"{w:>11}  {b['samples_per_s']:>8.1f}  {a['samples_per_s']:>8.1f}  {c['samples_per_s']:>8.1f}  "
              f"{a['samples_per_s'] / b['samples_per_s']:>4.2f}x  {b['cpu_ms_per_batch']:>8.2f}  "
              f"{a['cpu_ms_per_batch']:>8.2f}  {c['cpu_ms_per_batch']:>8.2f}  "
              f"{a['cpu_ms_per_batch'] / b['cpu_ms_per_batch']:>4.2f}x")
    print("x: after / before")


if __name__ == "__main__":
    main()
