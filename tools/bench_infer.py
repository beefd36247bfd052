"""Inference speed: refinement with the cached World vs recomputing it each step, and the whole inference call.

    .venv/bin/python tools/bench_infer.py [--repeats 3]        # CPU: the toy model and one full-width layer stack
    python tools/bench_infer.py --gpu [--repeats 5]            # GPU: awam_5b (30 + 30 layers), BF16, random weights

Each case builds a random model (docs/design.md#shapes widths for ``full``), one clip (batch 1)
with 16 text tokens, and times, in the same process and alternating, the median of
``--repeats`` runs of:

- ``refine cached``: :func:`awam_dist.infer.sampler.refine` with the World keys/values computed
  once and reused by the 8 Action-only steps;
- ``refine recomputed``: the same refinement recomputing the World every step;
- ``whole call``: :func:`awam_dist.infer.sampler.generate` (joint generation + cached refinement).

``--flops`` (also printed first by every run) counts the FLOPs of one inference chunk with
``torch.utils.flop_counter.FlopCounterMode`` on the meta device (shapes only, seconds): the toy
model and one World + one Action layer at full width, 35 + 35 + 8 steps, with the text
embeddings and text keys/values computed once per chunk (``after``) and per evaluation
(``before``: ``generate(reuse_text=False)``), both in the same invocation.

On the CPU the full-width case has 1 World and 1 Action layer and the whole call runs 4 + 4
joint steps (35 + 35 would take minutes here); the toy case and the GPU run use the paper's 35
+ 35 + 8. The GPU run prints the whole call against the 1.2 s budget (one 12-step chunk at 10 FPS).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from awam_dist.config import load_config
from awam_dist.infer.sampler import SamplerConfig, generate, refine
from awam_dist.model.awam import AffordanceWAM

REPO = Path(__file__).resolve().parents[1]
BUDGET_S = 1.2


def build(config: str, overrides: list[str], device: torch.device, dtype: torch.dtype) -> AffordanceWAM:
    torch.manual_seed(0)
    with torch.device(device):
        model = AffordanceWAM(load_config(REPO / config, overrides).model)
    return model.to(dtype).eval()


def timed(fn, device: torch.device) -> float:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    start = time.perf_counter()
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter() - start


def case(name: str, model: AffordanceWAM, sampler: SamplerConfig, repeats: int, device: torch.device) -> dict:
    g = torch.Generator(device).manual_seed(0)
    example = model.example_batch(1, generator=torch.Generator().manual_seed(0))
    history = example["rgb"][:, :, : model.cfg.history_slots].to(device)
    text, state = example["text"].to(device), example["state"].to(device)
    with torch.no_grad():
        first = generate(model, history, text, None, state, sampler, g)  # also the warm-up
    dtype = next(model.parameters()).dtype
    args = (model, first.world, history.to(dtype), text.to(dtype), None, state.to(dtype),
            first.action_before_refinement, sampler)
    runs = {"refine cached": [], "refine recomputed": [], "whole call": []}
    with torch.no_grad():
        for _ in range(repeats):
            runs["refine cached"].append(timed(lambda: refine(*args, g, cache=True), device))
            runs["refine recomputed"].append(timed(lambda: refine(*args, g, cache=False), device))
            runs["whole call"].append(timed(lambda: generate(model, history, text, None, state, sampler, g), device))
    out = {key: statistics.median(values) for key, values in runs.items()}
    print(f"{name}: refine cached {out['refine cached']:.3f} s, recomputed {out['refine recomputed']:.3f} s "
          f"(cache {out['refine recomputed'] / out['refine cached']:.2f}x faster); whole call "
          f"({sampler.world_steps} + {sampler.action_steps} joint + {sampler.refine_steps} refinement steps) "
          f"{out['whole call']:.3f} s")
    return out


def chunk_flops(config: str, overrides: list[str], text_tokens: int, sampler: SamplerConfig) -> dict[str, int]:
    """FLOPs of one inference chunk (batch 1) on the meta device: {'before': text per evaluation, 'after': once}."""
    with torch.device("meta"):
        model = AffordanceWAM(load_config(REPO / config, overrides).model)
    model = model.to(torch.bfloat16).eval()
    x = model.example_batch(1, text_tokens=text_tokens, device="meta")
    history = x["rgb"][:, :, : model.cfg.history_slots]
    out = {}
    for name, reuse in (("before", False), ("after", True)):
        with FlopCounterMode(display=False) as counter:
            generate(model, history, x["text"], None, x["state"], sampler, torch.Generator(), reuse_text=reuse)
        out[name] = counter.get_total_flops()
    return out


def print_flops() -> None:
    paper = SamplerConfig()
    steps = f"{paper.world_steps} + {paper.action_steps} + {paper.refine_steps} steps"
    print(f"FLOPs per inference chunk (batch 1, {steps}; FlopCounterMode on the meta device):")
    one_layer = ["model.world.num_layers=1", "model.action.num_layers=1"]
    for name, config, overrides, tokens in (("toy", "configs/model/toy.yaml", [], 16),
                                            ("full width, 1 + 1 layers", "configs/model/awam_5b.yaml", one_layer, 16),
                                            ("full width, 1 + 1 layers", "configs/model/awam_5b.yaml", one_layer, 512)):
        f = chunk_flops(config, overrides, tokens, paper)
        print(f"  {name}, {tokens} text tokens: before {f['before'] / 1e9:,.2f} GFLOP, after {f['after'] / 1e9:,.2f} "
              f"GFLOP ({100 * (1 - f['after'] / f['before']):.2f}% less)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--gpu", action="store_true")
    parser.add_argument("--flops", action="store_true", help="only the FLOPs per chunk (meta device, no timings)")
    args = parser.parse_args()
    print_flops()
    if args.flops:
        return
    paper = SamplerConfig()
    if args.gpu:
        if not torch.cuda.is_available():
            raise SystemExit("error: --gpu needs a CUDA device")
        device = torch.device("cuda")
        print(f"device: {torch.cuda.get_device_name(device)}, BF16, awam_5b with random weights, batch 1")
        out = case("awam_5b", build("configs/model/awam_5b.yaml", [], device, torch.bfloat16), paper, args.repeats,
                   device)
        verdict = "within" if out["whole call"] < BUDGET_S else "over"
        print(f"whole call {out['whole call']:.3f} s: {verdict} the {BUDGET_S} s budget of a 12-step chunk at 10 FPS")
        return
    cpu = torch.device("cpu")
    print(f"CPU ({torch.get_num_threads()} threads), fp32, random weights, batch 1")
    case("toy", build("configs/model/toy.yaml", [], cpu, torch.float32), paper, args.repeats, cpu)
    full = build("configs/model/awam_5b.yaml", ["model.world.num_layers=1", "model.action.num_layers=1"], cpu,
                 torch.float32)
    case("full width, 1 + 1 layers", full, SamplerConfig(world_steps=4, action_steps=4), args.repeats, cpu)


if __name__ == "__main__":
    main()
