"""Toy forward/backward of the whole AffordanceWAM on CPU, printing every loss term per step.

The stand-in for ``make demo`` until the trainer lands: it alternates a human micro-batch
(World only) and a robot micro-batch (joint World + Action) per optimiser step, the default
1:1 pattern of DESIGN section 3, on random batches of the configured shapes.

    python tools/toy_step.py --config configs/model/toy.yaml [--steps 30] [key=value ...]
"""

from __future__ import annotations

import argparse
import time

import torch

from awam_dist.config import load_config
from awam_dist.model import AffordanceWAM


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="configs/model/toy.yaml")
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("overrides", nargs="*", help="dotted.key=value config overrides")
    args = parser.parse_args()

    cfg = load_config(args.config, args.overrides)
    torch.manual_seed(cfg.run.seed)
    model = AffordanceWAM(cfg.model)
    counts = {name: sum(p.numel() for p in part.parameters())
              for name, part in (("world", model.world), ("action", model.action), ("codec", model.codec)) if part}
    print(f"AffordanceWAM from {args.config}: " + ", ".join(f"{k} {v:,}" for k, v in counts.items()))
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    data = torch.Generator().manual_seed(cfg.run.seed)
    batches = {kind: model.example_batch(args.batch, robot=kind == "robot", generator=data)
               for kind in ("human", "robot")}
    start = time.perf_counter()
    for step in range(1, args.steps + 1):
        optimizer.zero_grad(set_to_none=True)
        line = [f"step {step:3d}"]
        for kind in ("human", "robot"):  # one optimiser step = one human + one robot micro-batch
            terms = model.loss(batches[kind], generator=data)
            (terms["loss"] / 2).backward()
            line.append(f"{kind}: " + " ".join(f"{k.removeprefix('loss_')} {v.item():.3f}" for k, v in terms.items()))
        grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0).item()
        optimizer.step()
        print(" | ".join(line) + f" | grad_norm {grad_norm:.2f}", flush=True)
    print(f"{args.steps} steps in {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main()
