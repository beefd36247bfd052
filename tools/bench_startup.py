"""Benchmark: a fresh run's start-up from Wan2.2 weights on 4 gloo ranks, before and after each rank read only its rows.

Writes a mid-size World (configs/model/toy.yaml widened to 512 wide, 12 layers: 51 M World
parameters) in the official Wan2.2 layout as 2 safetensors shards with an index, then builds
the FSDP2 engine with ``run.wan_weights`` on 4 ranks, in fresh processes, twice:

- **before**: the engine of git revision ``--before`` (default ``BEFORE``): every rank initialised
  the whole model on the CPU, then read every tensor of the checkpoint whole and kept its shard;
- **after**: this checkout: the World's shards are allocated, not initialised, and each rank reads
  only its own rows of each tensor (``StoredTensor``).

Per rank: seconds from nothing to a loaded engine, tensor bytes read from the files (after:
counted by the loader; before: every tensor of the checkpoint, which that code read whole),
and a SHA-256 of its local shards, which must be the same before and after. (The files are
memory-mapped, so the operating system's read counters do not see these reads, and page-fault
counts are dominated by the model's own allocations: the loader's count is the measure.)

    awam-bench-startup        # or: python tools/bench_startup.py [--ranks 4] [--before REV]
"""

from __future__ import annotations

import argparse
import hashlib
import inspect
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from tools.ranks import REPO, export_revision, launch_workers, worker_main

BEFORE = "dd8c684"  # the last revision whose ranks initialised the World and read every Wan tensor whole
MID_SIZE = ["model.world.dim=512", "model.world.ffn_dim=2048", "model.world.num_layers=12",
            "model.world.num_heads=4", "model.world.text_dim=256", "model.world.freq_dim=256",
            "model.action.num_layers=12", "model.action.dim=128", "model.action.ffn_dim=256",
            "model.action.cross_head_dim=32", "dist.device=cpu", "dist.param_dtype=fp32"]


def write_weights(directory: Path) -> int:
    """The mid-size World, seeded, in the official layout as 2 shards with an index; its tensor bytes."""
    import torch
    from safetensors.torch import save_file

    from awam_dist.config import load_config
    from awam_dist.model import AffordanceWAM

    torch.manual_seed(0)
    model = AffordanceWAM(load_config(REPO / "configs" / "model" / "toy.yaml", MID_SIZE).model)
    state = {k.removeprefix("world."): v.detach().contiguous() for k, v in model.state_dict().items()
             if k.startswith("world.") and not k.startswith(("world.afd_", "world.heat_"))}
    directory.mkdir(parents=True)
    keys, weight_map = sorted(state), {}
    for i in range(2):
        name = f"diffusion_pytorch_model-{i + 1:05d}-of-00002.safetensors"
        save_file({k: state[k] for k in keys[i::2]}, directory / name)
        weight_map.update(dict.fromkeys(keys[i::2], name))
    (directory / "diffusion_pytorch_model.safetensors.index.json").write_text(json.dumps({"weight_map": weight_map}))
    return sum(v.numel() * v.element_size() for v in state.values())


def start_up(weights: str, env) -> dict:
    """Build the engine from ``weights`` as a fresh run does; what this rank spent and read, and its shards' digest."""
    import torch
    import torch.distributed as dist

    from awam_dist.config import load_config
    from awam_dist.distributed.engine import build_engine

    cfg = load_config(REPO / "configs" / "model" / "toy.yaml", [*MID_SIZE, f"run.wan_weights={weights}"])
    start = time.perf_counter()
    if "pretrained" in inspect.signature(build_engine).parameters:
        engine = build_engine(cfg, env, initialise=True, pretrained=weights)
    else:  # the revision before: initialise everything, then load
        engine = build_engine(cfg, env, initialise=True)
        engine.load_pretrained(weights)
    seconds = time.perf_counter() - start
    digest = hashlib.sha256()
    for name, param in sorted(engine.module.named_parameters()):
        local = param.to_local() if hasattr(param, "to_local") else param
        digest.update(name.encode() + local.detach().contiguous().view(torch.uint8).numpy().tobytes())
    report = getattr(engine, "load_report", None)
    mine = {"seconds": seconds, "bytes_read": None if report is None else report.bytes_read,
            "digest": digest.hexdigest()}
    ranks = [None] * env.world_size
    dist.all_gather_object(ranks, mine)
    return {"ranks": ranks, "awam_dist": str(Path(sys.modules["awam_dist"].__file__).parent)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ranks", type=int, default=4)
    parser.add_argument("--before", default=BEFORE, help="git revision of the 'before' start-up (default %(default)s)")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    parser.add_argument("--weights", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        from awam_dist.config import DistConfig

        worker_main(DistConfig(device="cpu"), lambda env: start_up(args.weights, env), args.out)

    with tempfile.TemporaryDirectory(prefix="bench_startup_") as tmp:
        tmp = Path(tmp)
        total = write_weights(tmp / "wan")
        worker = ["--weights", str(tmp / "wan")]
        before = launch_workers(__file__, args.ranks, worker, code=export_revision(args.before, tmp / "before"))
        after = launch_workers(__file__, args.ranks, worker)
    assert before["awam_dist"].startswith(str(tmp)) and not after["awam_dist"].startswith(str(tmp))
    for run in (before, after):
        for rank in run["ranks"]:
            rank["bytes_read"] = total if rank["bytes_read"] is None else rank["bytes_read"]
    same = [b["digest"] == a["digest"] for b, a in zip(before["ranks"], after["ranks"])]

    mib = 2**20
    print(f"mid-size World: {total / mib:.0f} MiB of Wan2.2 tensors in 2 shards (official layout); {args.ranks} gloo "
          f"ranks, {os.cpu_count()} cores; before = {args.before}, after = this checkout")
    print(f"\n{'rank':>4}  {'start-up s':^21}  {'tensor MiB read':^21}  shards equal")
    print(f"{'':>4}  {'before':>6} {'after':>6} {'ratio':>7}  {'before':>6} {'after':>6} {'ratio':>7}")
    for r, (b, a) in enumerate(zip(before["ranks"], after["ranks"])):
        print(f"{r:>4}  {b['seconds']:6.2f} {a['seconds']:6.2f} {b['seconds'] / a['seconds']:6.2f}x  "
              f"{b['bytes_read'] / mib:6.0f} {a['bytes_read'] / mib:6.0f} {b['bytes_read'] / a['bytes_read']:6.2f}x  "
              f"{same[r]}")
    if not all(same):
        raise SystemExit("the loaded shards differ from the revision before: the start-up changed the weights")


if __name__ == "__main__":
    main()
