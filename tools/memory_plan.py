"""Memory benchmark and planner: per-rank bytes of the FSDP2 training state, measured and planned.

Two tables:

1. **Measured, toy model.** For each world size (default 1, 2, 4) the tool re-launches
   itself under ``python -m torch.distributed.run --standalone --nproc_per_node=N`` on gloo
   CPU ranks (``--worker`` mode). Every rank runs two passes, each building a fresh
   ``FSDP2Engine`` from the toy config and running one optimiser step of the trainer's
   micro-batch sequence (``batch_kinds`` of step 0: one human and one robot micro-batch by
   default) on ``SyntheticSource`` batches, calling ``micro_step(batch, scale, pending)``
   with ``pending = parts_pending(kinds[micro + 1:])`` as the trainer does:

   - pass *default*: ``dist.defer_reduce_scatter=false`` (the engine's default: every
     micro-batch reduce-scatters, accumulated gradients stay sharded);
   - pass *defer*: ``dist.defer_reduce_scatter=true`` (a unit whose part is in ``pending``
     skips its reduce-scatter and FSDP2 keeps its unsharded gradient).

   Both passes set that key themselves, after any ``key=value`` override. Rank 0 reports
   the bytes of its local tensors (``to_local()``):

   - params: the sharded parameters, after materialisation;
   - grads: the sharded gradients after the last ``micro_step`` (before ``optimizer_step``
     zeroes them);
   - adamw: ``exp_avg`` + ``exp_avg_sq`` after the first ``optimizer_step`` (the scalar
     ``step`` counters are left out);
   - defer sum: params + grads + adamw of the defer pass (it should equal the default's:
     after the last micro-batch every gradient is reduce-scattered in both);
   - no-sync (defer pass only): the unsharded gradients FSDP2 holds between micro-batches,
     read from FSDP2's parameter groups after every micro-batch but the last (the maximum);
     the default pass is read the same way and must hold none (printed as a check);

   the sum params + grads + adamw of the default pass, its ratio to the first world size's
   sum (ideal 1/N), and what the planner below predicts for the same config, shard count and
   micro-batch kinds (a check of the planner). Each worker ends through
   ``awam_dist.distributed.env.finish`` (docs/design.md#the-gloo-exit-crash).

2. **Planned, awam_5b on 64 GPUs** (computed on the meta device, nothing is run).
   ``AffordanceWAM(load_config("configs/model/awam_5b.yaml").model)`` is built under
   ``torch.device("meta")``; ``parallelize.fsdp_groups`` gives the FSDP2 units (every
   parameter not in a unit belongs to the root unit, a World unit as in
   ``parallelize.fsdp_units``). Rows: FSDP over 64 ranks and HSDP 8 x 8 (replicate over 8
   nodes, shard over the 8 GPUs of a node), for Stage I (all trainable) and Stage II
   (``train.freeze: [world, codec]``), each step one human + one robot micro-batch
   (``train.grad_accum`` 2, ``data.robot_fraction`` 0.5) in either order (the worse is shown).

Accounting model (per GPU; rank 0 is reported because it holds the fullest shard):

- FSDP2 shards every parameter on dim 0 over the S ranks of the shard group, padding dim 0
  to a multiple of S: a rank holds ceil(d0 / S) rows of d1 x d2 ... elements (rank 0 always
  holds the full padded chunk). With HSDP the shard group is 8, so the replicas hold copies.
- params: every parameter's fp32 shard, frozen or not (the engine keeps frozen World and
  codec shards in fp32; that is what Stage II's frozen parameters cost).
- grads: fp32 shards (reduce dtype fp32) of the trainable parameters only. On the engine's
  default path every micro-batch reduce-scatters into them, so they are also what
  accumulates between micro-batches (under HSDP only the cross-replica all-reduce is deferred,
  with ``set_requires_all_reduce``, which costs no memory).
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
- kept: units built with ``reshard_after_forward=False`` (the Action blocks with
  ``dist.action_reshard_after_forward=false``) hold their gathered parameters from forward to backward;
  their full size is added to both gather terms (and leaves the largest-two bound).
- peak est. (the default path) = sum + max(gather fwd, gather bwd).
- no-sync (``dist.defer_reduce_scatter=true`` only): a unit whose part ('world', 'action',
  'codec') is in ``pending`` skips its reduce-scatter, and FSDP2 keeps its *unsharded*
  gradient, upcast to the fp32 reduce dtype, until the unit's last micro-batch: 4 bytes per
  trainable parameter of the unit, independent of the shard count. After micro-batch m the
  held parts are those that ran in micro-batches 0..m (human: World and codec; robot: also
  the Action Expert) and are in ``parts_pending(kinds[m + 1:])`` (run again later). With one
  human + one robot micro-batch that is the World and the codec in either order (robot
  first: the Action Expert is not pending and reduce-scatters at once; human first: it has
  no gradient yet), so Stage II, where only the Action Expert trains, holds none.
- peak defer = the largest, over micro-batches m but the last, of params + adamw + no-sync(m)
  + the sharded grads of the trainable units not held at m, plus max(gather fwd, gather bwd);
  never below peak est.
- Activations, the autograd graph, the bf16 all-gather input copies, communication buffers
  kept for reuse and allocator fragmentation are not counted.

Run (about 65 s on 2 CPU cores, mostly the three launches of two passes each; the planned
table alone takes a few seconds):

    .venv/bin/python tools/memory_plan.py [--config configs/stage1_toy.yaml] [--world-sizes 1,2,4]
                                          [--skip-measure] [key=value ...]

``key=value`` overrides go to the toy config (e.g. ``dist.mesh=hsdp dist.shard_size=2``).
"""

from __future__ import annotations

import argparse
import gc
import itertools
import math
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import torch


from awam_dist.config import load_config  # noqa: E402
from awam_dist.data.sampler import HUMAN, ROBOT  # noqa: E402
from awam_dist.distributed.parallelize import fsdp_groups  # noqa: E402
from awam_dist.model.awam import AffordanceWAM  # noqa: E402
from awam_dist.train.step import PARTS_RUN, parts_pending  # noqa: E402
from tools.ranks import launch_workers, worker_main  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TOY = REPO / "configs" / "stage1_toy.yaml"
FULL = REPO / "configs" / "model" / "awam_5b.yaml"
STAGE2_FROZEN = ["world", "codec"]  # train.freeze of Stage II (docs/design.md#stage-ii)
STEP_KINDS = [ROBOT, HUMAN]  # the paper's 1 human + 1 robot micro-batch per step (train.grad_accum default 2)
PASSES = {"default": ["dist.defer_reduce_scatter=false"], "defer": ["dist.defer_reduce_scatter=true"]}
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
    part: str  # 'world', 'action' or 'codec', as parallelize.fsdp_units assigns it (the root is 'world')
    params: list[tuple[str, torch.Tensor]]
    in_fp32: bool
    kept: bool = False  # stays gathered from its forward to its backward (reshard_after_forward=False)


def planned_units(model: AffordanceWAM, dist_cfg=None) -> list[Unit]:
    """The FSDP2 units of ``parallelize`` for ``dist_cfg`` (a DistConfig; None: the defaults): those of
    ``fsdp_groups``, then the root (the leftovers)."""
    names = {id(p): n for n, p in model.named_parameters()}
    module_names = {id(m): n for n, m in model.named_modules()}
    units, seen = [], set()
    for group in fsdp_groups(model, dist_cfg):
        params = [(names[id(p)], p) for m in group.modules for p in m.parameters()]
        seen.update(id(p) for _, p in params)
        first = module_names[id(group.modules[0])]
        label = first + (f" +{len(group.modules) - 1}" if len(group.modules) > 1 else "")
        units.append(Unit(label, first.split(".")[0], params, group.in_fp32, not group.reshard_after_forward))
    root = [(n, p) for n, p in model.named_parameters() if id(p) not in seen]
    units.append(Unit("<root>", "world", root, False))
    return units


def is_frozen(name: str, frozen: list[str]) -> bool:
    return any(name == f or name.startswith(f + ".") for f in frozen)


def held_parts(kinds: list[str]) -> list[set[str]]:
    """With defer_reduce_scatter, the parts holding unsharded gradients after each micro-batch but the last."""
    ran, held = set(), []
    for micro, kind in enumerate(kinds[:-1]):
        ran |= PARTS_RUN[kind]
        held.append(ran & parts_pending(kinds[micro + 1:]))
    return held


def plan(units: list[Unit], shard: int, frozen: list[str], kinds: list[str], frozen_width: int = FP32
         ) -> dict[str, int]:
    """Per-GPU bytes under the accounting model of the module docstring, for one step of micro-batch ``kinds``;
    ``frozen_width`` bytes per element of a frozen parameter's shard (``dist.frozen_dtype``: bf16 2, fp32 4)."""
    params = grads = adamw = 0
    grads_of, unsharded_of = {}, {}  # per part: sharded fp32 grads / unsharded fp32 grads of its trainable params
    fwd, bwd = [], []  # per unit: bytes gathered in forward / needed during its backward
    kept = sum((FP32 if u.in_fp32 else BF16) * shard * sum(shard_numel(p.shape, shard) for _, p in u.params)
               for u in units if u.kept)  # held from the forward through the backward
    for unit in units:
        width = FP32 if unit.in_fp32 else BF16
        gathered = sum(shard * shard_numel(p.shape, shard) for _, p in unit.params)  # padded full size
        trainable = [(n, p) for n, p in unit.params if not is_frozen(n, frozen)]
        for n, p in unit.params:
            params += (frozen_width if is_frozen(n, frozen) else FP32) * shard_numel(p.shape, shard)
        for _, p in trainable:
            grads += FP32 * shard_numel(p.shape, shard)
            adamw += 2 * FP32 * shard_numel(p.shape, shard)
            grads_of[unit.part] = grads_of.get(unit.part, 0) + FP32 * shard_numel(p.shape, shard)
            unsharded_of[unit.part] = unsharded_of.get(unit.part, 0) + FP32 * p.numel()
        if not unit.kept:
            fwd.append(width * gathered)
        if trainable:
            trainable_gathered = sum(shard * shard_numel(p.shape, shard) for _, p in trainable)
            # own parameters + own gradients (compute dtype) + fp32 reduce-scatter input; a kept unit's parameters
            # are already in `kept`, and it prefetches nothing
            own = 0 if unit.kept else width * gathered
            bwd.append((own, own + width * trainable_gathered + FP32 * trainable_gathered))
    fwd.sort(reverse=True)
    gather_fwd = kept + sum(fwd[:2])
    gather_bwd = kept
    if bwd:
        bwd.sort(key=lambda b: b[1], reverse=True)
        prefetch = max((b[0] for b in bwd[1:]), default=0)  # the next unit's gathered parameters
        gather_bwd += bwd[0][1] + prefetch
    total = params + grads + adamw
    transient = max(gather_fwd, gather_bwd)
    peak = total + transient
    accum, peak_defer = 0, peak
    for held in held_parts(kinds):
        unsharded = sum(unsharded_of.get(part, 0) for part in held)
        sharded = sum(b for part, b in grads_of.items() if part not in held)
        accum = max(accum, unsharded)
        peak_defer = max(peak_defer, params + adamw + unsharded + sharded + transient)
    return {"params": params, "grads": grads, "adamw": adamw, "sum": total, "gather_fwd": gather_fwd,
            "gather_bwd": gather_bwd, "kept": kept, "peak": peak, "accum": accum, "peak_defer": peak_defer}


def worst_order(units: list[Unit], shard: int, frozen: list[str], kinds: list[str], frozen_width: int = FP32
                ) -> dict[str, int]:
    """``plan`` for the ordering of ``kinds`` with the highest defer peak (the sampler shuffles them per step)."""
    plans = [plan(units, shard, frozen, list(order), frozen_width) for order in sorted(set(itertools.permutations(kinds)))]
    return max(plans, key=lambda p: (p["peak_defer"], p["accum"]))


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
    """Bytes of the unsharded gradients FSDP2 holds for units that skipped their reduce-scatter (FSDP2 internals)."""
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


def one_step(cfg, env) -> dict:
    """Build an engine, run step 0's micro-batches as the trainer does and one optimiser step; rank-local bytes."""
    from awam_dist.data.sampler import batch_kinds
    from awam_dist.data.synthetic import SyntheticSource
    from awam_dist.distributed.engine import FSDP2Engine

    torch.manual_seed(cfg.run.seed)
    start = time.perf_counter()
    engine = FSDP2Engine(cfg, env)
    model = engine.model
    source = SyntheticSource(cfg, model, env.rank, env.world_size)
    out = {"params": sum(local_bytes(p) for p in model.parameters()), "accum": 0}
    kinds = batch_kinds(cfg.run.seed, 0, cfg.train.grad_accum, cfg.data.robot_fraction)
    for micro, kind in enumerate(kinds):
        batch = source.batch(0, micro, kind, env.device)
        noise = batch.pop("noise")
        engine.micro_step(batch, 1 / len(kinds), parts_pending(kinds[micro + 1:]), noise=noise)
        if micro < len(kinds) - 1:
            out["accum"] = max(out["accum"], unsharded_grad_bytes(model))
    out["grads"] = sum(local_bytes(p.grad) for p in model.parameters())
    report = engine.optimizer_step()
    out["adamw"] = sum(local_bytes(state.get(key)) for state in engine.optimizer.state.values()
                       for key in ("exp_avg", "exp_avg_sq"))
    out.update(kinds=kinds, skipped=bool(report.skipped), seconds=time.perf_counter() - start,
               trainable=sum(p.numel() for p in model.parameters() if p.requires_grad),
               total=sum(p.numel() for p in model.parameters()))
    return out


def worker(args: argparse.Namespace) -> None:
    """One rank under torchrun: the default and the defer pass; rank 0 writes its byte counts to --out."""
    configs = {name: load_config(args.config, [*args.overrides, "dist.device=cpu", *extra])
               for name, extra in PASSES.items()}

    def work(env) -> dict:
        out = {"world_size": env.world_size}
        for name, cfg in configs.items():
            out[name] = one_step(cfg, env)
            gc.collect()  # the previous pass's engine
        return out

    # the passes differ only in defer_reduce_scatter, which the process-group setup ignores
    worker_main(configs["default"].dist, work, args.out)


def measure(config: str, world_size: int, overrides: list[str]) -> dict:
    """Launch ``world_size`` gloo ranks of this file in --worker mode; return rank 0's numbers."""
    return launch_workers(__file__, world_size, ["--config", str(config), *overrides], threads=1, timeout=600)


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


def state_sum(r: dict) -> int:
    return r["params"] + r["grads"] + r["adamw"]


def same(planned: int, measured: int) -> str:
    return f"{planned:,}" + (" =" if planned == measured else " !=")


def measured_table(config: str, world_sizes: list[int], overrides: list[str]) -> None:
    path = Path(config) if Path(config).exists() else REPO / config  # relative to here or to the repository
    model, cfg = meta_model(path, overrides)
    units = planned_units(model)
    results = []
    for n in world_sizes:
        t0 = time.perf_counter()
        result = measure(str(path.resolve()), n, overrides)
        result["wall"] = time.perf_counter() - t0
        shard = (cfg.dist.shard_size or n) if cfg.dist.mesh == "hsdp" else n  # as env.setup under --standalone
        result["plan"] = plan(units, shard, cfg.train.freeze, result["default"]["kinds"])
        results.append(result)
    first = results[0]["default"]
    base, base_n = state_sum(first), results[0]["world_size"]
    rows = []
    for r in results:
        default, defer, planned = r["default"], r["defer"], r["plan"]
        total = state_sum(default)
        rows.append([str(r["world_size"]), f"{default['params']:,}", f"{default['grads']:,}",
                     f"{default['adamw']:,}", f"{total:,}", f"{total / base:.3f}", f"{base_n / r['world_size']:.3f}",
                     same(planned["sum"], total), f"{state_sum(defer):,}" + (" =" if state_sum(defer) == total else " !="),
                     f"{defer['accum']:,}", same(planned["accum"], defer["accum"]), f"{r['wall']:.1f}"])
    print_table(f"Measured, toy model ({config}{' ' + ' '.join(overrides) if overrides else ''}; "
                f"{first['total']:,} parameters, {first['trainable']:,} trainable; "
                f"rank-0 local bytes after one optimiser step of {'+'.join(first['kinds'])}; "
                f"mesh {cfg.dist.mesh}, param {cfg.dist.param_dtype}, reduce {cfg.dist.reduce_dtype})",
                ["ranks", "params", "grads", "adamw", "sum", "ratio", "ideal", "planner sum", "defer: sum",
                 "defer: no-sync grads", "planner no-sync", "wall s"], rows)
    print("params/grads/adamw/sum: the default pass (dist.defer_reduce_scatter=false, every micro-batch "
          "reduce-scatters); ratio = sum / sum at the first world size; ideal = 1/N.")
    print("defer: the pass with dist.defer_reduce_scatter=true; no-sync grads = unsharded fp32 gradients held "
          "between micro-batches by the units whose part runs again (they do not shrink with N).")
    held = ", ".join(f"{r['world_size']}: {r['default']['accum']:,}" for r in results)
    print(f"check: unsharded gradient bytes held between micro-batches on the default pass (ranks: bytes): {held}")


def planned_table() -> None:
    model, cfg = meta_model(FULL)
    units = planned_units(model)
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
    rows = []
    for stage, frozen in (("I", []), ("II", STAGE2_FROZEN)):
        for mesh, shard in (("FSDP-64", 64), ("HSDP-8x8", 8)):
            p = worst_order(units, shard, frozen, STEP_KINDS)
            rows.append([f"Stage {stage} {mesh}", gib(p["params"]), gib(p["grads"]), gib(p["adamw"]), gib(p["sum"]),
                         gib(p["gather_fwd"]), gib(p["gather_bwd"]), gib(p["peak"]), gib(p["accum"]),
                         gib(p["peak_defer"])])
    print_table(f"Planned, awam_5b on 64 GPUs: GiB per GPU (rank 0, dim-0 padded shards; one human + one robot "
                f"micro-batch per step; activations not counted)",
                ["row", "params fp32", "grads fp32", "adamw 2xfp32", "sum", "gather fwd", "gather bwd",
                 "peak est.", "defer: no-sync grads", "defer: peak"], rows)
    print("peak est. = the engine's default (every micro-batch reduce-scatters into the sharded fp32 grads; HSDP "
          "defers only the all-reduce): sum + max(gather fwd, gather bwd).")
    held = sorted(set().union(*(h for order in itertools.permutations(STEP_KINDS) for h in held_parts(list(order)))))
    print(f"defer: dist.defer_reduce_scatter=true; no-sync grads = unsharded fp32 gradients of the trainable units of "
          f"{' + '.join(held)} held between the micro-batches (in either order); peak = params + adamw "
          "+ no-sync grads + the other sharded grads + max gather. Stage II: World and codec frozen, their fp32 "
          "shards still resident.")


# ------------------------------------------------------------------------------------ one config, all AC modes
def activations_for(configs: list[str], overrides: list[str], cfg, frozen_world: bool) -> dict[str, int]:
    """Activation bytes of the step's largest micro-batch (a robot one) per AC mode, from tools/bench_activations.py:
    measured on the meta device at 1 and 2 joint layers and ``train.micro_batch_size`` clips, then
    scaled linearly to the configured layer count (per-layer bytes = the 2-layer minus the 1-layer count)."""
    from tools.bench_activations import activation_bytes

    layers = max(cfg.model.world.num_layers, cfg.model.action.num_layers if cfg.model.action.enabled else 0)
    batch = cfg.train.micro_batch_size
    one, two = (activation_bytes(configs, overrides, n, batch, frozen_world=frozen_world) for n in (1, 2))
    total = lambda r: r["retained_layer"] + r["retained_other"]  # noqa: E731
    return {mode: total(one[mode]) + (layers - 1) * (total(two[mode]) - total(one[mode])) for mode in one}


def stage2_rows(model: AffordanceWAM, units: list[Unit], shard: int) -> list[list[str]]:
    """Checkpoint size and per-GPU parameter bytes of Stage II (World and codec frozen), before and after."""
    total = sum(p.numel() for p in model.parameters())
    action = sum(p.numel() for p in model.action.parameters())
    frozen = [(n, p) for u in units for n, p in u.params if is_frozen(n, STAGE2_FROZEN)]
    frozen_shard = sum(shard_numel(p.shape, shard) for _, p in frozen)
    return [
        ["checkpoint before: every parameter fp32 + Action AdamW (2 x fp32)", gib(FP32 * total + 2 * FP32 * action)],
        ["checkpoint after: Action Expert fp32 + its AdamW; the frozen World is referenced",
         gib(FP32 * action + 2 * FP32 * action)],
        ["per GPU: frozen World + codec shards in fp32 (dist.frozen_dtype=fp32)", gib(FP32 * frozen_shard)],
        ["per GPU: the same in bf16 (dist.frozen_dtype=bf16, no fp32 master)", gib(BF16 * frozen_shard)],
        ["per GPU saving of bf16 frozen weights", gib((FP32 - BF16) * frozen_shard)],
    ]


def config_plan(configs: list[str], world_size: int, overrides: list[str], gpu_mem_gib: float,
                gpus_per_node: int) -> None:
    """Per-GPU bytes of one config on ``world_size`` GPUs: state, all-gather working set and activations per AC mode."""
    from awam_dist.data.sampler import batch_kinds

    model, cfg = meta_model([Path(c) if Path(c).exists() else REPO / c for c in configs], overrides)
    units = planned_units(model, cfg.dist)
    shard = (cfg.dist.shard_size or gpus_per_node) if cfg.dist.mesh == "hsdp" else world_size
    frozen = list(cfg.train.freeze)
    frozen_width = {"bf16": BF16, "fp32": FP32}[getattr(cfg.dist, "frozen_dtype", "bf16")]
    kinds = batch_kinds(cfg.run.seed, 0, cfg.train.grad_accum, cfg.data.robot_fraction)
    state = worst_order(units, shard, frozen, list(kinds), frozen_width)
    frozen_world = "world" in frozen
    acts = activations_for(configs, overrides, cfg, frozen_world)
    budget = 0.9 * gpu_mem_gib * GiB
    print(f"{' + '.join(configs)}{' ' + ' '.join(overrides) if overrides else ''}: {world_size} GPUs, mesh "
          f"{cfg.dist.mesh} (shard group {shard}), micro-batch {cfg.train.micro_batch_size} clips, "
          f"{'+'.join(kinds)} per step, {'Stage II (frozen ' + ', '.join(frozen) + ')' if frozen else 'Stage I'}, "
          f"frozen weights {'bf16' if frozen_width == BF16 else 'fp32'}")
    base = [gib(state[k]) for k in ("params", "grads", "adamw")] + [gib(max(state["gather_fwd"], state["gather_bwd"]))]
    rows, fitting = [], []
    for mode in ("off", "selective", "full"):
        peak = state["peak"] + acts[mode]
        fits = peak <= budget
        fitting += [mode] * fits
        rows.append([mode, *base, gib(acts[mode]), gib(peak), "yes" if fits else "no"])
    print_table(f"GiB per GPU (rank 0); fits = peak <= 90% of --gpu-mem {gpu_mem_gib:g} GiB (the rest: allocator, "
                "NCCL buffers, fragmentation, not counted)",
                ["AC mode", "params", "grads", "optimizer", "all-gather", "activations", "peak", "fits"], rows)
    print("activations: the largest micro-batch (robot, joint path; Stage II: the adaptation objective) as "
          "tools/bench_activations.py measures it, scaled to the layer count and micro-batch")
    choice = fitting[0] if fitting else None  # off recomputes nothing, selective recomputes elementwise work only
    print(f"activation checkpointing that fits with the least recompute: {choice or 'none fits'}"
          f" (configured: {cfg.dist.activation_checkpointing})")
    if model.action is not None:
        action_units = [u for u in units if u.name.startswith("action.blocks")]
        unit_bytes = max(BF16 * sum(p.numel() for _, p in u.params) for u in action_units)
        kept_units = planned_units(model, replace(cfg.dist, action_reshard_after_forward=False))
        kept = worst_order(kept_units, shard, frozen, list(kinds), frozen_width)
        mode = cfg.dist.activation_checkpointing
        kept_peak = kept["peak"] + acts[mode]
        print(f"Action Expert: {len(action_units)} FSDP2 units "
              f"(dist.action_unit_blocks={cfg.dist.action_unit_blocks}), "
              f"{unit_bytes / 2**20:.0f} MiB gathered per unit; kept gathered from forward to backward they hold "
              f"{gib(kept['kept'])} GiB: peak with AC {mode} {gib(kept_peak)} GiB, "
              f"{'fits' if kept_peak <= budget else 'does not fit'} (dist.action_reshard_after_forward="
              f"{str(cfg.dist.action_reshard_after_forward).lower()})")
    if model.action is not None:
        print_table("Stage II at this size (World and codec frozen): GiB", ["row", "GiB"], stage2_rows(model, units, shard))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", action="append", help="training config (repeat to layer files); without "
                        "--world-size: the toy config to measure (default configs/stage1_toy.yaml)")
    parser.add_argument("--world-size", type=int, help="plan --config on this many GPUs: per-GPU bytes per AC mode")
    parser.add_argument("--gpu-mem", type=float, default=80.0, help="GiB per GPU for the fit (default 80)")
    parser.add_argument("--gpus-per-node", type=int, default=8, help="HSDP shard group when dist.shard_size is 0")
    parser.add_argument("--world-sizes", default="1,2,4", help="comma-separated rank counts to measure")
    parser.add_argument("--skip-measure", action="store_true", help="print only the planned table")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    parser.add_argument("overrides", nargs="*", help="dotted.key=value overrides of the toy config")
    args = parser.parse_args()
    if args.worker:
        args.config = args.config[-1]
        worker(args)  # does not return
    start = time.perf_counter()
    if args.world_size:
        config_plan(args.config or [str(TOY.relative_to(REPO))], args.world_size, args.overrides, args.gpu_mem,
                    args.gpus_per_node)
        print(f"\ntotal {time.perf_counter() - start:.1f} s")
        return
    args.config = (args.config or [str(TOY.relative_to(REPO))])[-1]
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
