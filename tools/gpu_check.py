"""The GPU check of issue 14: one unattended command, one table (training step, attention core, inference chunk).

    bash tools/gpu_check.sh                       # one H100/H200, after `make setup`; under 8 minutes
    .venv/bin/python tools/gpu_check.py --cpu-smoke   # the same pieces at toy size on the CPU (a few minutes)

Rows, each run in its own process with its own timeout (a failure or a hang costs that row, never the
table), in priority order, and skipped once ``--budget-s`` is spent:

- ``train <eager|compile> AC <off|selective|full>``: the trainer's step (engine.micro_step for one human
  and one robot micro-batch, the on-device reduction, engine.optimizer_step with the skip decided on
  the device) at the paper's widths with 8 of the 30 World and Action layers, the paper micro-batch (4
  clips, 880 World + 13 action tokens each, 64 text tokens), BF16 under FSDP2 on one GPU, random
  weights, synthetic batches made before the timing. tokens/s and MFU (awam_dist/train/flops.py,
  against the card's dense BF16 peak) over ``--steps`` steps after 2 warm-up steps (compilation), peak
  memory, and the host syncs of one more step counted with ``torch.cuda.set_sync_debug_mode("warn")``
  (forward, backward, reduction and optimiser; CPU smoke: tensor reads by the host,
  metrics.HostReads).
- ``attention core <dense|decomposition>``: Masked Joint Self-Attention of one full-width joint layer
  (640 RGB+afd + 240 heat + 13 action tokens, 24 x 128 heads), forward + backward in BF16: one
  dense boolean-mask SDPA vs the mask-free decomposition (awam_dist/model/joint.py; the CPU version
  of this comparison is tools/bench_joint_attention.py).
- ``inference <eager|compiled|cudagraph>``: one full-size chunk (awam_5b, 30 + 30 layers, batch 1, 35 +
  35 joint + 8 refinement steps, BF16, random weights) through awam_dist.infer.sampler.generate,
  the steps run by sampler.compile_steps (``compiled``: every block's forward compiled, fullgraph;
  ``cudagraph``: the joint and the Action-only step captured as CUDA graphs and replayed);
  median latency over ``--repeats`` chunks after 2 warm-up chunks, against the 1.2 s of a 12-step
  chunk at 10 FPS.
- ``float8 parity``: ``dist.float8`` (torchao) vs BF16, 2 full-width layers, the same 8 steps on the
  same batches: the last loss of each and their relative difference (GPU only).

``--cpu-smoke`` runs the same code at toy size on gloo (fp32, 2 + 1 steps, the compiled row with AC
off only, no CUDA graphs, no float8): what this repository's CPU machines can check. ``--only
SUBSTRING`` keeps the rows whose name contains it; ``--json FILE`` also writes the rows.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
import warnings
from pathlib import Path

import torch

from tools.bench_infer import BUDGET_S, build, timed  # BUDGET_S: a 12-step chunk at 10 FPS

REPO = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- rows
def rows(smoke: bool) -> list[dict]:
    """The table's rows in priority order (the most telling first, so a spent budget costs the least)."""
    def train(compile_: bool, ac: str) -> dict:
        return {"name": f"train {'compile' if compile_ else 'eager'} AC {ac}", "kind": "train", "compile": compile_,
                "ac": ac, "timeout": 360 if compile_ else 240}

    out = [train(False, "off"), train(True, "off"),
           {"name": "inference eager", "kind": "infer", "mode": "eager", "timeout": 200},
           {"name": "attention core", "kind": "attention", "timeout": 120},
           {"name": "inference compiled", "kind": "infer", "mode": "compiled", "timeout": 400 if smoke else 300}]
    if not smoke:  # CUDA graphs need CUDA
        out.append({"name": "inference cudagraph", "kind": "infer", "mode": "cudagraph", "timeout": 300})
    out += [train(False, "selective"), train(False, "full")]
    if not smoke:  # on 2 CPU cores each compiled row takes minutes; the smoke run compiles AC off only
        out += [train(True, "selective"), train(True, "full")]
    out.append({"name": "float8 parity", "kind": "float8", "timeout": 240})
    return out


def train_config(smoke: bool, compile_: bool, ac: str, layers: int = 8, extra: tuple = ()):
    from awam_dist.config import load_config

    common = ["data.source=synthetic", "log.wandb=disabled", "log.val_every=0", "log.preview_every=0",
              "train.grad_accum=2", "optim.warmup_steps=0", f"dist.compile={str(compile_).lower()}",
              "run.dir=/tmp/awam_gpu_check"]
    if ac != "off":  # the default; a bare `off` would read as YAML false
        common.append(f"dist.activation_checkpointing={ac}")
    if smoke:
        return load_config(REPO / "tests" / "configs" / "plain_toy.yaml",
                           [*common, "dist.device=cpu", "dist.param_dtype=fp32", "train.micro_batch_size=1", *extra])
    return load_config(REPO / "configs" / "model" / "awam_5b.yaml",
                       [*common, "dist.device=cuda", "dist.param_dtype=bf16", "train.micro_batch_size=4",
                        "data.text_tokens=64", f"model.world.num_layers={layers}",
                        f"model.action.num_layers={layers}", *extra])


def random_weights(engine, seed: int = 0) -> None:
    """Small random values in every local shard, on the device (a full-size CPU initialisation takes minutes)."""
    g = torch.Generator(engine.env.device).manual_seed(seed)
    with torch.no_grad():
        for name, p in engine.module.named_parameters():
            local = p.to_local() if hasattr(p, "to_local") else p
            if name.endswith("bias"):
                local.zero_()
            elif "norm" in name:
                local.fill_(1.0)
            else:
                local.copy_(torch.randn(local.shape, generator=g, device=local.device, dtype=torch.float32) * 0.02)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def count_syncs(device: torch.device, fn) -> int:
    """Device syncs caused by ``fn()``: CUDA's sync debug mode warnings on a GPU, host reads of tensors on the CPU."""
    from awam_dist.train.metrics import HostReads

    if device.type != "cuda":
        with HostReads() as reads:
            fn()
        return reads.count
    sync(device)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            fn()
        finally:
            torch.cuda.set_sync_debug_mode("default")
    return sum("synchroniz" in str(w.message) for w in caught)


class MadeAhead:
    """A data source whose batches were made before the timing (data is not what this measures): the synthetic
    source's batches for ``steps`` steps, served as the trainer's step asks for them."""

    wait_s, bad_samples = 0.0, 0

    def __init__(self, source, cfg, steps: int, device: torch.device):
        from awam_dist.train.step import step_plans

        self.batches = {}
        for step in range(steps):
            for micro, kind in enumerate(step_plans(cfg, step)[1]):
                self.batches[step, micro] = source.batch(step, micro, kind, device)

    def batch(self, step: int, micro: int, kind: str, device: torch.device) -> dict:
        return dict(self.batches[step, micro])  # a copy: the step takes the noise out of it

    def prefetch(self, step: int, micro: int, kind: str, device: torch.device) -> None:
        pass


def train_steps(cfg, env, steps: int, warmup: int = 2, losses: bool = False) -> dict:
    """The trainer's step (awam_dist.train.step.TrainStep) ``warmup + steps`` times, then once more with its syncs
    counted; tokens/s, MFU, peak memory."""
    from awam_dist.data.synthetic import SyntheticSource
    from awam_dist.distributed.engine import build_engine
    from awam_dist.train.flops import device_peak_flops
    from awam_dist.train.metrics import read_values
    from awam_dist.train.step import TERMS, TrainStep

    torch.manual_seed(0)
    engine = build_engine(cfg, env, initialise=False)
    random_weights(engine)
    total = warmup + steps + 1
    made = MadeAhead(SyntheticSource(cfg, engine.module, env.rank, env.world_size), cfg, total, env.device)
    train_step = TrainStep(cfg, env, engine, made, end=total)
    for step in range(warmup):
        train_step(step)
    sync(env.device)
    if env.device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(env.device)
    history, flops, tokens = [], 0.0, 0
    start = time.perf_counter()
    for step in range(warmup, warmup + steps):
        done = train_step(step)
        history.append(done.sums[TERMS.index("loss")])
        flops += done.flops
        tokens += done.tokens
    sync(env.device)
    elapsed = time.perf_counter() - start
    syncs = count_syncs(env.device, lambda: train_step(total - 1))
    peak = device_peak_flops(env.device)
    out = {"tokens_per_s": tokens / elapsed, "mfu": flops / elapsed / peak if peak else None,
           "step_s": elapsed / steps, "syncs_per_step": syncs,
           "mem_peak_gib": torch.cuda.max_memory_allocated(env.device) / 2**30 if env.device.type == "cuda" else None}
    if losses:
        out["losses"] = [v[0] / 2 for v in read_values(history)]  # sum over the two micro-batches' mean losses
    return out


def attention_core(device: torch.device, dtype: torch.dtype, repeats: int) -> dict:
    """Forward + backward of the attention core, dense mask vs decomposition, median seconds of each."""
    from awam_dist.model.joint import (action_attention, attention_layout, dense_masked_attention,
                                       joint_attention_mask, world_attention)

    lengths, action, heads, head_dim = {"rgb": 400, "afd": 240, "heat": 240}, 13, 24, 128
    n, layout = sum(lengths.values()), attention_layout(lengths)
    visible = layout.action_keys
    g = torch.Generator(device).manual_seed(0)

    def leaf(tokens):
        return torch.randn(1, heads, tokens, head_dim, generator=g, device=device, dtype=dtype).requires_grad_()

    (wq, wk, wv), (aq, ak, av) = [leaf(n) for _ in range(3)], [leaf(action) for _ in range(3)]
    mask = joint_attention_mask({**lengths, "action": action}).to(device)

    def dense():
        out = dense_masked_attention(torch.cat([wq, aq], 2), torch.cat([wk, ak], 2), torch.cat([wv, av], 2), mask)
        out.float().square().mean().backward()

    def decomposition():
        w = world_attention(wq, wk, wv, layout.world_groups)
        a = action_attention(aq, ak, av, wk[:, :, :visible], wv[:, :, :visible])
        ((w.float().square().sum() + a.float().square().sum()) / (w.numel() + a.numel())).backward()

    for fn in (dense, decomposition):  # warm-up
        fn(), fn()
    times = {"dense": [], "decomposition": []}
    for _ in range(repeats):  # alternating
        for name, fn in (("dense", dense), ("decomposition", decomposition)):
            times[name].append(timed(fn, device))
    out = {f"{k}_s": statistics.median(v) for k, v in times.items()}
    return out


def inference_chunk(device: torch.device, smoke: bool, mode: str, repeats: int) -> dict:
    """Median latency of one chunk (35 + 35 + 8 steps, batch 1) with the steps run as ``mode``."""
    from awam_dist.config import SamplerConfig
    from awam_dist.infer.sampler import compile_steps, generate

    config = "configs/model/toy.yaml" if smoke else "configs/model/awam_5b.yaml"
    model = compile_steps(build(config, [], device, torch.float32 if smoke else torch.bfloat16), mode)
    x = model.example_batch(1, generator=torch.Generator().manual_seed(0), text_tokens=64, device=device)
    history, text, state = x["rgb"][:, :, : model.cfg.history_slots], x["text"], x["state"]
    sampler = SamplerConfig()

    def chunk():
        generate(model, history, text, None, state, sampler, torch.Generator(device).manual_seed(0))

    start = time.perf_counter()
    chunk(), chunk()  # warm-up (compilation, CUDA-graph recording)
    sync(device)
    warm = time.perf_counter() - start
    times = [timed(chunk, device) for _ in range(repeats)]
    return {"latency_s": statistics.median(times), "warmup_s": warm,
            "mem_peak_gib": torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else None}


def float8_parity(env, steps: int = 8) -> dict:
    """The same ``steps`` steps in BF16 and with dist.float8, 2 full-width layers: last losses and their gap."""
    out = {}
    for name, extra in (("bf16", ()), ("float8", ("dist.float8=true",))):
        cfg = train_config(False, False, "off", layers=2, extra=extra)
        out[name] = train_steps(cfg, env, steps - 1, warmup=1, losses=True)["losses"]
        torch.cuda.empty_cache()
    gap = max(abs(a - b) / abs(a) for a, b in zip(out["bf16"], out["float8"]))
    return {"loss_bf16": out["bf16"][-1], "loss_float8": out["float8"][-1], "max_rel_gap": gap}


# ----------------------------------------------------------------------------- worker and table
def work(row: dict, smoke: bool, steps: int, repeats: int, env) -> dict:
    device = env.device
    if row["kind"] == "train":
        return train_steps(train_config(smoke, row["compile"], row["ac"]), env, steps)
    if row["kind"] == "attention":
        return attention_core(device, torch.float32 if smoke else torch.bfloat16, repeats * (2 if smoke else 20))
    if row["kind"] == "infer":
        return inference_chunk(device, smoke, row["mode"], repeats)
    if row["kind"] == "float8":
        if device.type != "cuda":
            return {"note": "GPU only (dist.float8 is refused on the CPU)"}
        return float8_parity(env)
    raise ValueError(row["kind"])


def worker(args) -> None:
    from awam_dist.config import load_config
    from tools.ranks import worker_main

    row = next(r for r in rows(args.cpu_smoke) if r["name"] == args.item)
    dist_cfg = load_config(REPO / "tests" / "configs" / "plain_toy.yaml",
                           ["dist.device=cpu" if args.cpu_smoke else "dist.device=cuda"]).dist
    worker_main(dist_cfg, lambda env: work(row, args.cpu_smoke, args.steps, args.repeats, env), args.out)


def run_row(row: dict, args, timeout: float) -> dict:
    from tools.ranks import launch_workers

    start = time.perf_counter()
    worker_args = ["--item", row["name"], "--steps", str(args.steps), "--repeats", str(args.repeats)]
    worker_args += ["--cpu-smoke"] if args.cpu_smoke else []
    try:
        result = launch_workers(__file__, 1, worker_args, threads=torch.get_num_threads(), timeout=timeout)
        status = "ok"
    except subprocess.TimeoutExpired:
        result, status = {}, f"timeout ({timeout:.0f} s)"
    except RuntimeError as exc:
        lines = [line.strip() for line in str(exc).splitlines() if "Error" in line or "error:" in line]
        result, status = {}, "failed: " + (lines[-1][:160] if lines else str(exc).splitlines()[0][:160])
    return {**row, **result, "status": status, "wall_s": time.perf_counter() - start}


def fmt(value, spec: str, scale: float = 1.0) -> str:
    return "-" if value is None else format(value * scale if scale != 1.0 else value, spec)


def table(results: list[dict], device: str) -> str:
    header = ["row", "tokens/s", "MFU", "peak GiB", "syncs/step", "latency", "note"]
    lines = []
    for r in results:
        note = r.get("note") or ("" if r["status"] == "ok" else r["status"])
        latency = "-"
        if r["kind"] == "infer" and "latency_s" in r:
            latency = f"{r['latency_s']:.3f} s"
            note = note or f"{'within' if r['latency_s'] < BUDGET_S else 'over'} {BUDGET_S} s; warm-up " \
                           f"{r['warmup_s']:.0f} s"
        if r["kind"] == "attention" and "dense_s" in r:
            latency = f"{1e3 * r['dense_s']:.2f} / {1e3 * r['decomposition_s']:.2f} ms"
            note = note or f"dense / decomposition, x{r['dense_s'] / r['decomposition_s']:.2f}"
        if r["kind"] == "float8" and "loss_bf16" in r:
            note = note or (f"loss bf16 {r['loss_bf16']:.4f}, float8 {r['loss_float8']:.4f}, max rel gap "
                            f"{100 * r['max_rel_gap']:.2f}% over 8 steps")
        if r["kind"] == "train" and "step_s" in r:
            note = note or f"{r['step_s']:.3f} s/step"
        lines.append([r["name"], fmt(r.get("tokens_per_s"), ",.0f"), fmt(r.get("mfu"), ".1f", 100) +
                      ("%" if r.get("mfu") is not None else ""), fmt(r.get("mem_peak_gib"), ".1f"),
                      fmt(r.get("syncs_per_step"), "d"), latency, note])
    widths = [max(len(h), *(len(line[i]) for line in lines)) for i, h in enumerate(header)]
    out = [f"device: {device}"]
    for line in (header, ["-" * w for w in widths], *lines):
        out.append("| " + " | ".join(cell.ljust(w) for cell, w in zip(line, widths)) + " |")
    return "\n".join(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cpu-smoke", action="store_true", help="toy sizes on the CPU (no GPU needed)")
    parser.add_argument("--only", default="", help="rows whose name contains this")
    parser.add_argument("--steps", type=int, default=None, help="timed training steps (default 5; smoke 2)")
    parser.add_argument("--repeats", type=int, default=None, help="timed inference chunks (default 5; smoke 1)")
    parser.add_argument("--budget-s", type=float, default=450, help="rows start only while this much time is left")
    parser.add_argument("--json", help="also write the rows to this file")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    parser.add_argument("--item", help=argparse.SUPPRESS)
    args = parser.parse_args()
    args.steps = args.steps or (2 if args.cpu_smoke else 5)
    args.repeats = args.repeats or (1 if args.cpu_smoke else 5)
    if args.worker:
        worker(args)
    if not args.cpu_smoke and not torch.cuda.is_available():
        raise SystemExit("error: no CUDA device (use --cpu-smoke for the toy-size CPU run)")
    device = "cpu (smoke: toy sizes, fp32)" if args.cpu_smoke else \
        f"{torch.cuda.get_device_name(0)}, torch {torch.__version__}"
    start, results = time.perf_counter(), []
    for row in rows(args.cpu_smoke):
        if args.only not in row["name"]:
            continue
        left = args.budget_s - (time.perf_counter() - start)
        if left < 20:
            results.append({**row, "status": "not run (budget spent)"})
            continue
        results.append(run_row(row, args, min(row["timeout"], left)))
        print(f"[{time.perf_counter() - start:5.0f} s] {row['name']}: {results[-1]['status']}", file=sys.stderr,
              flush=True)
    print(table(results, device))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
