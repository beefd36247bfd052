"""Training speed benchmark: one optimiser step's wall time split by part, samples/s at 1 vs 2 ranks, and at
full width on a GPU tokens/s and MFU.

CPU (default)::

    .venv/bin/python tools/bench_train.py [--config configs/stage1_toy.yaml] [--ranks 1,2] [key=value ...]

For each rank count the tool re-launches itself under ``torch.distributed.run`` (gloo ranks;
``OMP_NUM_THREADS`` = cores / ranks, so every run uses the whole machine) and each rank runs the
trainer's own step: the curriculum's micro-batch plans at the end of its ramps (the Action phase,
``--step`` to choose another), ``source.batch`` from the config's data (the toy MetaWorld shards
of ``make data``), ``engine.micro_step`` per micro-batch and ``engine.optimizer_step``. After
``--warmup`` untimed steps, ``--steps`` steps are timed and split into

- data: ``source.batch`` (reading, decoding, collating);
- World forward and Action forward: forward hooks on ``model.world`` and ``model.action`` (every
  call: the fixed-World path runs the World twice, a predicted World more often);
- other forward: the rest of the model call (codec, loss terms);
- backward: ``micro_step`` minus its forward (with activation checkpointing it includes the
  recomputation);
- optimiser: ``optimizer_step`` (gradient norm, clipping, AdamW).

Rank 0's means are printed with samples/s (global) and the ratio to the first rank count. The
hooks synchronise the GPU, so the split costs a little speed there.

GPU (``--gpu``): the paper's widths (configs/model/awam_5b.yaml: World 3072 / 14336 / 24 heads,
Action 1024 / 4096, 880 World tokens per clip) with ``--layers`` of the 30 World and Action layers,
BF16 compute under FSDP2 on one device, ``--batch`` clips per micro-batch (one human and one robot
micro-batch per step, joint path), synthetic batches; it prints the split plus tokens/s and MFU
from awam_dist/train/flops.py against the device's dense BF16 peak.

    python tools/bench_train.py --gpu --layers 4 --batch 8 [dist.activation_checkpointing=full]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import torch


from awam_dist.config import load_config  # noqa: E402
from tools.ranks import launch_workers, worker_main  # noqa: E402

REPO = Path(__file__).resolve().parents[1]

PARTS = ("data", "world_forward", "action_forward", "other_forward", "backward", "optimiser")
BENCH = ("log.wandb=disabled", "log.val_every=0", "log.preview_every=0")


def steady_step(cfg) -> int:
    """The first update at which every curriculum ramp has reached its end (0 in Stage II)."""
    s = cfg.schedule
    if s.stage == "stage2":
        return 0
    ramps = (s.lambda_action, s.p_joint, s.p_sync, s.p_predicted_world)
    return s.calibration_steps + s.world_warmup_steps + max(r.delay + r.steps for r in ramps)


class PartTimer:
    """Seconds spent inside forward calls of named modules (pre/post forward hooks, nested calls allowed)."""

    def __init__(self, modules: dict[str, torch.nn.Module], device: torch.device):
        self.device, self.seconds, self.started = device, {name: 0.0 for name in modules}, {}
        for name, module in modules.items():
            if module is not None:
                module.register_forward_pre_hook(lambda m, args, name=name: self._start(name))
                module.register_forward_hook(lambda m, args, out, name=name: self._stop(name))

    def now(self) -> float:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return time.perf_counter()

    def _start(self, name: str) -> None:
        self.started[name] = self.now()

    def _stop(self, name: str) -> None:
        self.seconds[name] += self.now() - self.started.pop(name)

    def take(self) -> dict[str, float]:
        out, self.seconds = self.seconds, dict.fromkeys(self.seconds, 0.0)
        return out


def run_steps(cfg, env, steps: int, warmup: int, start_step: int) -> dict:
    """The trainer's step (awam_dist.train.step.TrainStep), ``warmup`` + ``steps`` times from ``start_step``; mean
    seconds per part and step, and the last step's summed loss (``loss``: the trainer's step gives the same)."""
    from awam_dist.data.shards import ShardSource
    from awam_dist.data.synthetic import SyntheticSource
    from awam_dist.distributed.engine import build_engine
    from awam_dist.train.flops import device_peak_flops
    from awam_dist.train.step import TERMS, TrainStep

    torch.manual_seed(cfg.run.seed)
    engine = build_engine(cfg, env)
    model = engine.model
    source = (ShardSource.from_config(cfg, engine.module, env.rank, env.world_size) if cfg.data.source == "shards"
              else SyntheticSource(cfg, engine.module, env.rank, env.world_size))
    timer = PartTimer({"root": engine.module, "world": model.world, "action": model.action}, env.device)
    train_step = TrainStep(cfg, env, engine, source, end=start_step + warmup + steps, clock=timer.now)
    totals = dict.fromkeys(PARTS + ("step",), 0.0)
    flops = samples = tokens = 0.0
    for i in range(warmup + steps):
        begin = timer.now()
        timer.take()
        done = train_step(start_step + i)
        forward = timer.take()  # inside the micro-batches' forward calls
        if i < warmup:
            continue
        part = {"data": done.seconds["batch"], "world_forward": forward["world"], "action_forward": forward["action"],
                "other_forward": forward["root"] - forward["world"] - forward["action"],
                "backward": done.seconds["compute"] - forward["root"], "optimiser": done.seconds["update"]}
        for name in PARTS:
            totals[name] += part[name]
        totals["step"] += timer.now() - begin
        flops += done.flops
        samples += cfg.train.micro_batch_size * len(done.kinds)
        tokens += done.tokens
    loss = float(done.sums[TERMS.index("loss")]) / (done.counts[TERMS.index("loss")] * env.world_size)
    source.close()
    mean = {name: value / steps for name, value in totals.items()}
    peak = device_peak_flops(env.device)
    mean.update(samples_per_s=samples * env.world_size / totals["step"], tokens_per_s=tokens * env.world_size
                / totals["step"], mfu=flops / totals["step"] / peak if peak else None, loss=loss,
                paths=[p.name for p in done.plans], world_size=env.world_size,
                device=torch.cuda.get_device_name(env.device) if env.device.type == "cuda" else "cpu",
                mem_peak_gib=torch.cuda.max_memory_allocated(env.device) / 2 ** 30 if env.device.type == "cuda"
                else None)
    return mean


def worker(args: argparse.Namespace) -> None:
    """One rank under torchrun: time the steps; rank 0 writes its means to --out."""
    cfg = load_config(args.config, [*BENCH, *args.overrides])
    start = args.step if args.step >= 0 else steady_step(cfg)
    worker_main(cfg.dist, lambda env: run_steps(cfg, env, args.steps, args.warmup, start), args.out)


def launch(args: argparse.Namespace, ranks: int, threads: int) -> dict:
    return launch_workers(__file__, ranks, ["--config", str(args.config), "--steps", str(args.steps), "--warmup",
                                            str(args.warmup), "--step", str(args.step), *args.overrides], threads)


def print_results(results: list[dict]) -> None:
    base = results[0]
    header = ["ranks", *(f"{p} ms" for p in PARTS), "step ms", "samples/s", "vs first", "tokens/s", "MFU"]
    rows = []
    for r in results:
        rows.append([str(r["world_size"]), *(f"{1e3 * r[p]:.1f}" for p in PARTS), f"{1e3 * r['step']:.1f}",
                     f"{r['samples_per_s']:.2f}", f"{r['samples_per_s'] / base['samples_per_s']:.2f}x",
                     f"{r['tokens_per_s']:,.0f}", "-" if r["mfu"] is None else f"{100 * r['mfu']:.1f}%"])
    widths = [max(len(h), *(len(row[i]) for row in rows)) for i, h in enumerate(header)]
    for line in (header, ["-" * w for w in widths], *rows):
        print("  ".join(cell.rjust(w) for cell, w in zip(line, widths)))
    print(f"device: {base['device']}; micro-batch paths of the last step: {', '.join(base['paths'])}"
          + (f"; peak memory {base['mem_peak_gib']:.1f} GiB" if base["mem_peak_gib"] else ""))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(REPO / "configs" / "stage1_toy.yaml"))
    parser.add_argument("--ranks", default="1,2", help="rank counts to compare (CPU)")
    parser.add_argument("--steps", type=int, default=10, help="timed optimiser steps")
    parser.add_argument("--warmup", type=int, default=3, help="untimed steps first")
    parser.add_argument("--step", type=int, default=-1, help="first step's index (-1: where the ramps have ended)")
    parser.add_argument("--gpu", action="store_true", help="full width on one GPU (BF16, FSDP2)")
    parser.add_argument("--layers", type=int, default=4, help="--gpu: World and Action layers (of 30)")
    parser.add_argument("--batch", type=int, default=8, help="--gpu: clips per micro-batch")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    parser.add_argument("overrides", nargs="*", help="dotted.key=value config overrides")
    args = parser.parse_args()
    if args.worker:
        worker(args)
    if args.gpu:
        if not torch.cuda.is_available():
            raise SystemExit("error: --gpu needs a CUDA device")
        args.config = str(REPO / "configs" / "model" / "awam_5b.yaml")
        args.overrides = [f"model.world.num_layers={args.layers}", f"model.action.num_layers={args.layers}",
                          "dist.device=cuda", "dist.param_dtype=bf16", "data.source=synthetic", "data.text_tokens=64",
                          f"train.micro_batch_size={args.batch}", "train.grad_accum=2", *args.overrides]
        args.step = 0
        print_results([launch(args, 1, 8)])
        return
    cores = os.cpu_count() or 1
    ranks = [int(r) for r in args.ranks.split(",")]
    print(f"{Path(args.config).name}: {args.warmup} warm-up + {args.steps} timed optimiser steps per rank count, "
          f"{cores} cores shared by the ranks")
    print_results([launch(args, n, max(1, cores // n)) for n in ranks])


if __name__ == "__main__":
    main()
