"""Export a training checkpoint to one consolidated safetensors file plus its resolved config.

    python tools/export.py --checkpoint runs/X/checkpoints/step_00001000 --out model.safetensors [--dtype bf16|fp32]

Writes ``model.safetensors`` (every model parameter under its module name: ``world.``,
``action.``, ``codec.``) and ``model.yaml`` beside it (the resolved config saved in the
checkpoint). Checkpoints are trusted files of your own runs (DCP metadata and DeepSpeed's
files are pickles): do not export checkpoints from untrusted sources. Works on FSDP2 (DCP) and DeepSpeed checkpoints, in one
process, without a process group; the whole model is held once in CPU memory.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import torch
from safetensors.torch import save_file

from awam_dist.distributed.checkpoint import completeness_problem, consolidated_model_state
from awam_dist.distributed.parallelize import DTYPES



def model_state(checkpoint: Path) -> dict[str, torch.Tensor]:
    if (checkpoint / "deepspeed").is_dir():
        from awam_dist.distributed.deepspeed import consolidated_model_state_deepspeed

        return consolidated_model_state_deepspeed(checkpoint)
    return consolidated_model_state(checkpoint)


def export(checkpoint: Path, out: Path, dtype: str = "bf16") -> Path:
    problem = completeness_problem(checkpoint)
    if problem:
        raise SystemExit(f"error: {checkpoint} is not a complete checkpoint: {problem}")
    config = checkpoint / "config.yaml"
    if not config.is_file():  # checkpoints written before configs were saved in them: the run's own
        config = checkpoint.parent.parent / "config.yaml"
    if not config.is_file():
        raise SystemExit(f"error: no resolved config in {checkpoint} or its run directory")
    state = {k: v.to(DTYPES[dtype]).contiguous() for k, v in model_state(checkpoint).items()}
    out.parent.mkdir(parents=True, exist_ok=True)
    save_file(state, str(out), metadata={"format": "pt", "source": str(checkpoint), "dtype": dtype})
    shutil.copyfile(config, out.with_suffix(".yaml"))
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, required=True, help="a checkpoints/step_<N> directory")
    parser.add_argument("--out", type=Path, required=True, help="FILE.safetensors")
    parser.add_argument("--dtype", choices=sorted(DTYPES), default="bf16")
    args = parser.parse_args(argv)
    out = export(args.checkpoint, args.out, args.dtype)
    print(f"wrote {out} and {out.with_suffix('.yaml')}", file=sys.stderr)


if __name__ == "__main__":
    main()
