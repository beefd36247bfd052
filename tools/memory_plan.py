"""Memory benchmark and planner: per-rank bytes of the FSDP2 training state, measured and planned.

Two tables:

1. **Measured, toy model.** For each world size (default 1, 2, 4) the tool re-launches
   itself under ``python -m torch.distributed.run --standalone --nproc_per_node=N`` on gloo
   CPU ranks (``--worker`` mode). Every rank builds the real ``FSDP2Engine`` from the toy
   config and runs one optimiser step of the trainer's micro-batch sequence (one human and
   one robot micro-batch by default) on ``SyntheticSource`` batches. Rank 0 then reports
   the bytes of its local tensors (``to_local()``):

   - params: the sharded parameters, after materialisation;
   - grads: the sharded gradients right after ``micro_step(..., last=True)`` (after the
     reduce-scatter, before ``optimizer_step`` zeroes them);
   - adamw: ``exp_avg`` + ``exp_avg_sq`` after the first ``optimizer_step`` (the scalar
     ``step`` counters are left out);
   - no-sync: the unsharded gradients FSDP2 holds between micro-batches while gradient sync
     is off (``set_requires_gradient_sync(False)`` on every micro-batch but the last), read
     from FSDP2's parameter groups after the first micro-batch;

   the sum params + grads + adamw, its ratio to the 1-rank sum (ideal 1/N), and the sum the
   planner below predicts for the same config and shard count (a check of the planner).
   Each worker ends through ``awam_dist.dist.env.finish`` (DESIGN section 9).

2. **Planned, awam_5b on 64 GPUs** (computed on the meta device, nothing is run).
   ``AffordanceWAM(load_config("configs/model/awam_5b.yaml").model)`` is built under
   ``torch.device("meta")``; ``parallelize.fsdp_groups`` gives the FSDP2 units (every
   parameter not in a unit belongs to the root unit). Rows: FSDP over 64 ranks and HSDP
   8 x 8 (replicate over 8 nodes, shard over the 8 GPUs of a node), for Stage I (all
   trainable) and Stage II (``train.freeze: [world, codec]``).

Accounting model (per GPU; rank 0 is reported because it holds the fullest shard):

- FSDP2 shards every parameter on dim 0 over the S ranks of the shard group, padding dim 0
  to a multiple of S: a rank holds ceil(d0 / S) rows of d1 x d2 ... elements (rank 0 always
  holds the full padded chunk). With HSDP the shard group is 8, so the replicas hold copies.
- params: every parameter's fp32 shard, frozen or not (the engine keeps frozen World and
  codec shards in fp32; that is what Stage II's frozen parameters cost).
- grads: fp32 shards (reduce dtype fp32) of the trainable parameters only.
- adamw: two fp32 moments per trainable parameter shard.
- sum = params + grads + adamw: the state that lives through a step.
- gather fwd: the transient all-gather working set of the forward: the full (padded)
  parameters of the unit being computed plus the prefetched next one, in the unit's compute
  dtype (bf16; fp32 for the time-embedding, head and codec units). Bounded by the two
  largest units, which is exact here because the largest units (World blocks) run back to back.
- gather bwd: during backward of a trainable unit, its full parameters plus the prefetched
  next (previous-in-forward) unit, its unsharded gradients in the compute dtype, and the
  fp32 reduce-scatter input FSDP2 copies them into (reduce dtype fp32); the largest
  trainable unit is the bound. In Stage II the frozen World gets no backward (no parameter
  of it and no input of it requires grad), so only Action units count.
- no-sync accumulation: with ``train.grad_accum`` > 1 the engine turns gradient sync off on
  every micro-batch but the last. FSDP2 then keeps each unit's *unsharded* gradient, upcast
  to the fp32 reduce dtype, until the last micro-batch: 4 bytes per trainable parameter of
  the whole model, independent of the shard count (the sharded grads are None at that time).
- peak est. = params + adamw + (no-sync accumulation if grad_accum > 1 else grads)
  + max(gather fwd, gather bwd); peak synced = sum + max(gather fwd, gather bwd), what it would
  be if every micro-batch reduce-scattered into the sharded fp32 grads (for HSDP: keep the
  reduce-scatter, defer only the all-reduce with ``set_requires_all_reduce``). Activations,
  the autograd graph, the bf16 all-gather input copies, communication buffers kept for reuse
  and allocator fragmentation are not counted. The no-sync figure assumes every trainable
  parameter got a gradient before the last micro-batch (a robot micro-batch came first);
  after a human one the Action Expert holds none yet.

Run (about 40 s on 2 CPU cores; the planned table alone takes a few seconds):

    .venv/bin/python tools/memory_plan.py [--config configs/stage1_toy.yaml] [--world-sizes 1,2,4]
                                          [--skip-measure] [key=value ...]

``key=value`` overrides go to the toy config (e.g. ``dist.mesh=hsdp dist.shard_size=2``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import torch

from awam_dist.config import load_config
from awam_dist.dist.parallelize import fsdp_groups
from awam_dist.model.awam import AffordanceWAM

REPO = Path(__file__).resolve().parents[1]
TOY = REPO / "configs" / "stage1_toy.yaml"
FULL = REPO / "configs" / "model" / "awam_5b.yaml"
STAGE2_FROZEN = ["world", "codec"]  # train.freeze of Stage II (DESIGN section 5)
GiB = 2**30
FP32, BF16 = 4, 2


# ------------------------------------------------------------------------------------ planner
def shard_numel(shape: torch.Size, shard: int) -> int:
    """Elements of rank 0's dim-0 shard after FSDP2 pads dim 0 to a multiple of ``shard``."""
    if len(shape) == 0:
        return 1
    return math.ceil(shape[0] / shard) * math.prod(shape[1:])


@dataclass
class Unit:
    name: str
    params: list[tuple[str, torch.Tensor]]
    in_fp32: bool


def fsdp_units(model: AffordanceWAM) -> list[Unit]:
    """The FSDP2 units of ``parallelize``: those of ``fsdp_groups``, then the root (the leftovers)."""
    names = {id(p): n for n, p in model.named_parameters()}
    module_names = {id(m): n for n, m in model.named_modules()}
    units, seen = [], set()
    for modules, in_fp32 in fsdp_groups(model):
        params = [(names[id(p)], p) for m in modules for p in m.parameters()]
        seen.update(id(p) for _, p in params)
        label = module_names[id(modules[0])] + (f" +{len(modules) - 1}" if len(modules) > 1 else "")
        units.append(Unit(label, params, in_fp32))
    root = [(n, p) for n, p in model.named_parameters() if id(p) not in seen]
    units.append(Unit("<root>", root, False))
    return units


def is_frozen(name: str, frozen: list[str]) -> bool:
    return any(name == f or name.startswith(f + ".") for f in frozen)


def plan(units: list[Unit], shard: int, frozen: list[str], grad_accum: int) -> dict[str, int]:
    """Per-GPU bytes under the accounting model of the module docstring."""
    params = grads = adamw = accum = 0
    fwd, bwd = [], []  # per unit: bytes gathered in forward / needed during its backward
    for unit in units:
        width = FP32 if unit.in_fp32 else BF16
        gathered = sum(shard * shard_numel(p.shape, shard) for _, p in unit.params)  # padded full size
        trainable = [(n, p) for n, p in unit.params if not is_frozen(n, frozen)]
        for _, p in unit.params:
            params += FP32 * shard_numel(p.shape, shard)
        for _, p in trainable:
            grads += FP32 * shard_numel(p.shape, shard)
            adamw += 2 * FP32 * shard_numel(p.shape, shard)
            accum += FP32 * p.numel()
        fwd.append(width * gathered)
        if trainable:
            trainable_gathered = sum(shard * shard_numel(p.shape, shard) for _, p in trainable)
            # own parameters + own gradients (compute dtype) + fp32 reduce-scatter input
            bwd.append((width * gathered, width * gathered + width * trainable_gathered + FP32 * trainable_gathered))
    fwd.sort(reverse=True)
    gather_fwd = sum(fwd[:2])
    gather_bwd = 0
    if bwd:
        bwd.sort(key=lambda b: b[1], reverse=True)
        prefetch = max((b[0] for b in bwd[1:]), default=0)  # the next unit's gathered parameters
        gather_bwd = bwd[0][1] + prefetch
    total = params + grads + adamw
    transient = max(gather_fwd, gather_bwd)
    peak = params + adamw + (accum if grad_accum > 1 else grads) + transient
    return {"params": params, "grads": grads, "adamw": adamw, "sum": total, "gather_fwd": gather_fwd,
            "gather_bwd": gather_bwd, "accum": accum if grad_accum > 1 else 0, "peak": peak,
            "peak_synced": total + transient}


def meta_model(config: Path | str, overrides: list[str] = ()) -> tuple[AffordanceWAM, object]:
    cfg = load_config(config, list(overrides))
    with torch.device("meta"):
        model = AffordanceWAM(cfg.model)
    return model, cfg


# ------------------------------------------------------------------------------------ worker
def local_bytes(t: torch.Tensor | None) -> int:
    if t is None:
        return 0
    if hasattr(t, "to_local"):
        t = t.to_local()
    return t.numel() * t.element_size()


def unsharded_grad_bytes(model: torch.nn.Module) -> int:
    """Bytes of the unsharded gradients FSDP2 holds while gradient sync is off (FSDP2 internals)."""
    from torch.distributed.fsdp import FSDPModule

    total, groups = 0, {}
    for module in model.modules():  # the modules of one grouped fully_shard([a, b]) share one state
        group = module._get_fsdp_state()._fsdp_param_group if isinstance(module, FSDPModule) else None
        if group is not None:
            groups[id(group)] = group
    for group in groups.values():
        for fsdp_param in group.fsdp_params:
            grad = fsdp_param.unsharded_accumulated_grad
            if grad is None and hasattr(fsdp_param, "_unsharded_param"):
                grad = fsdp_param._unsharded_param.grad
            total += local_bytes(grad)
    return total


def worker(args: argparse.Namespace) -> None:
    """One rank under torchrun: one optimiser step of the engine; rank 0 writes its byte counts to --out."""
    from awam_dist.data.sampler import batch_kinds
    from awam_dist.data.synthetic import SyntheticSource
    from awam_dist.dist import env as dist_env
    from awam_dist.dist.engine import FSDP2Engine

    cfg = load_config(args.config, [*args.overrides, "dist.device=cpu"])
    env = dist_env.setup(cfg.dist)
    status = 0
    try:
        torch.manual_seed(cfg.run.seed)
        start = time.perf_counter()
        engine = FSDP2Engine(cfg, env)
        model = engine.model
        source = SyntheticSource(cfg, model, env.rank, env.world_size)
        out = {"world_size": env.world_size, "params": sum(local_bytes(p) for p in model.parameters()),
               "accum": 0}
        kinds = batch_kinds(cfg.run.seed, 0, cfg.train.grad_accum, cfg.data.robot_fraction)
        for micro, kind in enumerate(kinds):
            batch = source.batch(0, micro, kind, env.device)
            noise = batch.pop("noise")
            last = micro == len(kinds) - 1
            engine.micro_step(batch, last=last, scale=1 / len(kinds), noise=noise)
            if not last:
                out["accum"] = max(out["accum"], unsharded_grad_bytes(model))
        out["grads"] = sum(local_bytes(p.grad) for p in model.parameters())
        report = engine.optimizer_step()
        out["adamw"] = sum(local_bytes(state.get(key)) for state in engine.optimizer.state.values()
                           for key in ("exp_avg", "exp_avg_sq"))
        out.update(kinds=kinds, skipped=report.skipped, seconds=time.perf_counter() - start,
                   trainable=sum(p.numel() for p in model.parameters() if p.requires_grad),
                   total=sum(p.numel() for p in model.parameters()))
        if env.is_main:
            Path(args.out).write_text(json.dumps(out))
    except Exception:
        traceback.print_exc()
        status = 1
    dist_env.finish(status)


def measure(config: str, world_size: int, overrides: list[str]) -> dict:
    """Launch ``world_size`` gloo ranks of this file in --worker mode; return rank 0's numbers."""
    with tempfile.TemporaryDirectory(prefix="memory_plan-") as tmp:
        out = Path(tmp) / "rank0.json"
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={world_size}",
               str(Path(__file__).resolve()), "--worker", "--config", str(config), "--out", str(out), *overrides]
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
        if proc.returncode != 0 or not out.exists():
            raise RuntimeError(f"{' '.join(cmd)} failed with status {proc.returncode}:\n"
                               f"{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}")
        return json.loads(out.read_text())


# ------------------------------------------------------------------------------------ printing
def print_table(title: str, headers: list[str], rows: list[list[str]]) -> None:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]
    line = "  ".join("-" * w for w in widths)
    print(f"\n{title}")
    print("  ".join(h.rjust(w) if i else h.ljust(w) for i, (h, w) in enumerate(zip(headers, widths))))
    print(line)
    for row in rows:
        print("  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(row, widths))))


def gib(n: int) -> str:
    return f"{n / GiB:.2f}"


def measured_table(config: str, world_sizes: list[int], overrides: list[str]) -> None:
    path = Path(config) if Path(config).exists() else REPO / config  # relative to here or to the repository
    model, cfg = meta_model(path, overrides)
    units = fsdp_units(model)
    results = []
    for n in world_sizes:
        t0 = time.perf_counter()
        result = measure(str(path.resolve()), n, overrides)
        result["wall"] = time.perf_counter() - t0
        shard = (cfg.dist.shard_size or n) if cfg.dist.mesh == "hsdp" else n  # as env.setup under --standalone
        result["plan"] = plan(units, shard, cfg.train.freeze, cfg.train.grad_accum)
        results.append(result)
    base = results[0]["params"] + results[0]["grads"] + results[0]["adamw"]
    base_n = results[0]["world_size"]
    rows = []
    for r in results:
        total = r["params"] + r["grads"] + r["adamw"]
        planned = r["plan"]["sum"]
        rows.append([str(r["world_size"]), f"{r['params']:,}", f"{r['grads']:,}", f"{r['adamw']:,}", f"{total:,}",
                     f"{total / base:.3f}", f"{base_n / r['world_size']:.3f}",
                     f"{planned:,}" + (" =" if planned == total else " !="), f"{r['accum']:,}",
                     f"{r['plan']['accum']:,}", f"{r['wall']:.1f}"])
    first = results[0]
    print_table(f"Measured, toy model ({config}{' ' + ' '.join(overrides) if overrides else ''}; "
                f"{first['total']:,} parameters, {first['trainable']:,} trainable; "
                f"rank-0 local bytes after one optimiser step of {'+'.join(first['kinds'])}; "
                f"mesh {cfg.dist.mesh}, param {cfg.dist.param_dtype}, reduce {cfg.dist.reduce_dtype})",
                ["ranks", "params", "grads", "adamw", "sum", "ratio", "ideal", "planner sum", "no-sync grads",
                 "planner no-sync", "wall s"], rows)
    print("ratio = sum / sum at the first world size; ideal = 1/N. no-sync grads = unsharded fp32 gradients "
          "held after the first (no-sync) micro-batch: they do not shrink with N.")


def planned_table() -> None:
    model, cfg = meta_model(FULL)
    units = fsdp_units(model)
    count = {name: sum(p.numel() for p in part.parameters()) for name, part in model.named_children()}
    backbone = sum(p.numel() for n, p in model.world.named_parameters() if not n.startswith(("afd_", "heat_")))
    total = sum(count.values())
    sizes = sorted(((sum(p.numel() for _, p in u.params), u.name) for u in units), reverse=True)
    action_block = max(sum(p.numel() for _, p in u.params) for u in units if u.name.startswith("action.blocks"))
    print(f"\nawam_5b ({FULL.relative_to(REPO)}) on the meta device: {total:,} parameters = world "
          f"{count['world']:,} (Wan2.2-TI2V-5B backbone {backbone:,} + afd/heat streams "
          f"{count['world'] - backbone:,}) + action {count['action']:,} + codec {count['codec']:,}")
    print(f"{len(units)} FSDP2 units (incl. root); largest: {sizes[0][1]} {sizes[0][0]:,}; "
          f"Action block {action_block:,}; Stage II trainable (action only): {count['action']:,}")
    grad_accum = 2  # the paper's 1 human + 1 robot micro-batch per step (train.grad_accum default)
    rows = []
    for stage, frozen in (("I", []), ("II", STAGE2_FROZEN)):
        for mesh, shard in (("FSDP-64", 64), ("HSDP-8x8", 8)):
            p = plan(units, shard, frozen, grad_accum)
            rows.append([f"Stage {stage} {mesh}", gib(p["params"]), gib(p["grads"]), gib(p["adamw"]), gib(p["sum"]),
                         gib(p["gather_fwd"]), gib(p["gather_bwd"]), gib(p["accum"]), gib(p["peak"]),
                         gib(p["peak_synced"])])
    print_table("Planned, awam_5b on 64 GPUs: GiB per GPU (rank 0, dim-0 padded shards; activations not counted)",
                ["row", "params fp32", "grads fp32", "adamw 2xfp32", "sum", "gather fwd", "gather bwd",
                 "no-sync grads", "peak est.", "peak synced"], rows)
    print(f"peak est. = params + adamw + no-sync grads (grad_accum {grad_accum}; grads instead when 1) "
          "+ max(gather fwd, gather bwd); peak synced = the same with gradients reduce-scattered on every "
          "micro-batch (sum + max gather). Stage II: World and codec frozen, their fp32 shards still resident.")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(TOY.relative_to(REPO)), help="toy training config")
    parser.add_argument("--world-sizes", default="1,2,4", help="comma-separated rank counts to measure")
    parser.add_argument("--skip-measure", action="store_true", help="print only the planned table")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    parser.add_argument("overrides", nargs="*", help="dotted.key=value overrides of the toy config")
    args = parser.parse_args()
    if args.worker:
        worker(args)  # does not return
    start = time.perf_counter()
    if not args.skip_measure:
        try:
            measured_table(args.config, [int(n) for n in args.world_sizes.split(",")], args.overrides)
        except RuntimeError as exc:  # a worker failed: its output is in the message
            print(f"error: {exc}", file=sys.stderr)
            sys.exit(1)
    planned_table()
    print(f"\ntotal {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main()
