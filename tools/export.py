"""Export a training checkpoint: a self-contained policy bundle for a robot machine, or one safetensors file.

    python tools/export.py --checkpoint runs/X --bundle bundles/X [--dtype bf16|fp32] [--encoders DIR]
        [--stats FILE ...] [--max-shard-size 5GB] [--copy-encoders-below 1GB] [--world-steps 35 ...]
    python tools/export.py --checkpoint runs/X/checkpoints/step_00001000 --out model.safetensors [--dtype bf16|fp32]
    python tools/export.py --verify bundles/X

``--bundle DIR`` writes everything serving needs and nothing that points back at the training
machine (awam_dist/infer/bundle.py has the layout): the weights (sharded above
``--max-shard-size``), the resolved config, the normalisation statistics of the data sets the
config trains on (``data.stats``, or ``--stats``), the sampler defaults (the run's ``sampler``
settings, or the sampler options given here), the frozen encoders (``log.encoders`` or found
beside the data shards, or ``--encoders``; a component larger than ``--copy-encoders-below`` is
named by its files' SHA-256 instead of copied), and a README model card (run directory, step,
the validation metrics at that step). ``tools/serve_policy.py --checkpoint DIR`` serves it.

``--out FILE.safetensors`` writes every model parameter under its module name (``world.``,
``action.``, ``codec.``), ``FILE.yaml`` beside it (the resolved config) and ``FILE.sha256`` (both
files' SHA-256, ``sha256sum -c`` format, checked by every loader); loading that still
needs the training machine's statistics and encoders. ``--verify DIR`` checks every file of a
bundle against its manifest's SHA-256.

``--checkpoint`` is a checkpoint directory or a run directory (its newest complete checkpoint).
Checkpoints are trusted files of your own runs (DCP metadata and DeepSpeed's files are
pickles): do not export checkpoints from untrusted sources. Works on FSDP2 (DCP) and DeepSpeed
checkpoints, in one process, without a process group; the whole model is held once in CPU memory.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
from dataclasses import fields, replace
from pathlib import Path

import torch
from safetensors.torch import save_file

from awam_dist.config import Config, load_config
from awam_dist.distributed.checkpoint import consolidated_model_state, model_checkpoint
from awam_dist.distributed.verify import completeness_problem, read_meta, write_export_digests
from awam_dist.distributed.parallelize import DTYPES
from awam_dist.infer import bundle as bundles
from awam_dist.infer.sampler import SamplerConfig, add_sampler_arguments, sampler_overrides

SIZE_UNITS = {"": 1, "b": 1, "kb": 10**3, "mb": 10**6, "gb": 10**9, "tb": 10**12,
              "kib": 2**10, "mib": 2**20, "gib": 2**30, "tib": 2**40}


def model_state(checkpoint: Path) -> dict[str, torch.Tensor]:
    if (checkpoint / "deepspeed").is_dir():
        from awam_dist.distributed.deepspeed import consolidated_model_state_deepspeed

        return consolidated_model_state_deepspeed(checkpoint)
    return consolidated_model_state(checkpoint)


def cast(state: dict[str, torch.Tensor], dtype: str) -> dict[str, torch.Tensor]:
    """``state`` in ``dtype``, converted tensor by tensor so that the model is never held twice in two dtypes."""
    for name in list(state):
        state[name] = state.pop(name).to(DTYPES[dtype]).contiguous()
    return state


def checkpoint_config_file(checkpoint: Path) -> Path:
    config = checkpoint / "config.yaml"
    if not config.is_file():  # checkpoints written before configs were saved in them: the run's own
        config = checkpoint.parent.parent / "config.yaml"
    if not config.is_file():
        raise SystemExit(f"error: no resolved config in {checkpoint} or its run directory")
    return config


def export(checkpoint: Path, out: Path, dtype: str = "bf16") -> Path:
    """One consolidated safetensors file plus its config (``FILE.yaml``)."""
    problem = completeness_problem(checkpoint)
    if problem:
        raise SystemExit(f"error: {checkpoint} is not a complete checkpoint: {problem}")
    config = checkpoint_config_file(checkpoint)
    state = cast(model_state(checkpoint), dtype)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_file(state, str(out), metadata={"format": "pt", "source": str(checkpoint), "dtype": dtype})
    shutil.copyfile(config, out.with_suffix(".yaml"))
    write_export_digests(out, out.with_suffix(".yaml"))
    return out


def parse_size(text: str) -> int:
    """'5GB', '500MiB', '1e9' or a byte count -> bytes (kB/MB/GB are powers of 10, KiB/MiB/GiB of 2)."""
    match = re.fullmatch(r"\s*([0-9.e+]+)\s*([a-zA-Z]*)\s*", text)
    unit = match.group(2).lower() if match else None
    if match is None or unit not in SIZE_UNITS:
        raise argparse.ArgumentTypeError(f"not a size: {text!r} (e.g. 5GB, 500MiB, 1000000)")
    try:
        value = float(match.group(1)) * SIZE_UNITS[unit]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a size: {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"a size must be positive, got {text!r}")
    return int(value)


def run_directory(checkpoint: Path) -> Path | None:
    return checkpoint.parent.parent if checkpoint.parent.name == "checkpoints" else None


def metrics_at(run_dir: Path | None, step: int) -> tuple[dict, dict]:
    """(the last training row at or before ``step``, the last row with validation losses) of metrics.jsonl."""
    train, validation = {}, {}
    path = run_dir / "metrics.jsonl" if run_dir else None
    if path is None or not path.is_file():
        return train, validation
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except ValueError:
            continue  # a line cut off by a crash
        if not isinstance(row, dict) or not isinstance(row.get("step"), int) or row["step"] > step:
            continue
        train = row
        if any(k.startswith("val/") for k in row):
            validation = row
    return train, validation


def model_card(cfg: Config, source: dict, parameters: int, dtype: str, datasets: list[str],
               control_hz: dict[str, float], sampler: SamplerConfig, train: dict, validation: dict,
               encoders: dict[str, str]) -> str:
    m, sources = cfg.model, ", ".join(f"{s.name} ({s.kind}, weight {s.weight:g})" for s in cfg.data.sources)
    lines = [
        "# AffordanceWAM policy bundle", "",
        f"Exported from checkpoint `{source['checkpoint']}` (step {source['step']} of {cfg.train.steps}, "
        f"{source['stage']}) of the run `{source['run_dir']}`.", "",
        "## Model", "",
        f"- {parameters:,} parameters, {dtype} weights; World {m.world.num_layers} layers x {m.world.dim}, "
        f"Action Expert {m.action.num_layers} layers x {m.action.dim}",
        f"- input: the last {m.history_frames} RGB frames of {m.image_height} x {m.image_width}, "
        f"state [{m.action.state_dim}], an instruction; output: an action chunk [{m.action.chunk}, "
        f"{m.action.action_dim}] in the data set's units, one action per frame",
        f"- control rate: {', '.join(f'{k} {v:g} Hz' for k, v in control_hz.items()) or 'unknown'}",
        f"- sampler defaults: {', '.join(f'{f.name} {getattr(sampler, f.name)}' for f in fields(sampler))}", "",
        "## Training", "",
        f"- data: {sources or 'synthetic batches'}; statistics of {', '.join(datasets)}",
        f"- initialised from: {cfg.run.init_from or cfg.run.wan_weights or 'random weights'}",
        f"- optimiser: lr {cfg.optim.lr:g}, {cfg.optim.schedule} schedule, {cfg.train.steps} steps; "
        f"frozen: {', '.join(cfg.train.freeze) or 'nothing'}",
    ]
    if train:
        losses = {k: v for k, v in train.items() if k.startswith("loss") and isinstance(v, (int, float))}
        lines.append(f"- training losses at step {train['step']}: "
                     + ", ".join(f"{k} {v:.4g}" for k, v in sorted(losses.items())))
    lines += ["", "## Validation", ""]
    scores = {k: v for k, v in validation.items() if k.startswith("val/") and "/loss_" in k and isinstance(v, (int, float))}
    if scores:
        lines += [f"At step {validation['step']} (metrics.jsonl):", ""]
        lines += [f"- {k}: {v:.4g}" for k, v in sorted(scores.items())]
    else:
        lines.append("No validation metrics were logged up to this step (log.val_every).")
    lines += ["", "## Frozen encoders", ""]
    lines += [f"- {name}: {where}" for name, where in encoders.items()]
    lines += ["", "## Serving", "", "```",
              "python tools/serve_policy.py --checkpoint THIS_DIR --port 8765"
              + ("" if len(datasets) == 1 else " --dataset NAME"),
              "```", "",
              "Clients speak openpi's websocket protocol (`openpi_client.websocket_client_policy."
              "WebsocketClientPolicy`); one request is `{frames, state, prompt}`, one reply `{actions}` "
              "(docs/serving.md).", ""]
    return "\n".join(lines)


def export_bundle(checkpoint: Path, out: Path, dtype: str = "bf16", encoders: Path | None = None,
                  stats: list[str] | None = None, sampler: dict | None = None,
                  max_shard_bytes: int = bundles.DEFAULT_MAX_SHARD_BYTES,
                  copy_encoders_below: int = bundles.DEFAULT_COPY_ENCODERS_BELOW) -> Path:
    """A policy bundle at ``out`` from ``checkpoint`` (a checkpoint or run directory); ``sampler`` overrides fields."""
    from awam_dist.data.stats import load_stats
    from awam_dist.infer.policy import control_rates, encoders_of

    if out.exists() and (not out.is_dir() or any(out.iterdir())):  # before reading a model of many GB
        raise SystemExit(f"error: {out} exists and is not an empty directory; choose a new bundle directory")
    try:
        checkpoint = model_checkpoint(checkpoint)
    except ValueError as exc:
        raise SystemExit(f"error: {exc}") from None
    config_file = checkpoint_config_file(checkpoint)
    cfg = load_config(config_file)
    stats_files = list(stats or cfg.data.stats)
    if not stats_files:
        raise SystemExit("error: the config has no data.stats; pass the statistics file with --stats")
    table = load_stats(stats_files)
    if encoders is None:
        encoders = encoders_of(cfg)
    if encoders is None:
        raise SystemExit("error: no frozen encoders found beside the config's data; pass --encoders DIR")
    chosen = replace(cfg.sampler, **(sampler or {}))
    chosen.check()
    state = cast(model_state(checkpoint), dtype)
    meta = read_meta(checkpoint)
    run_dir = run_directory(checkpoint)
    source = {"checkpoint": str(checkpoint.resolve()), "run_dir": str(run_dir.resolve()) if run_dir else None,
              "step": meta.get("step"), "world_size": meta.get("world_size"), "stage": cfg.schedule.stage,
              "dtype": dtype}
    rates = control_rates(cfg)
    train, validation = metrics_at(run_dir, meta.get("step", 0))
    where = {}
    for name in bundles.COMPONENTS:
        size = sum(p.stat().st_size for p in (Path(encoders) / name).rglob("*") if p.is_file())
        where[name] = (f"copied ({size:,} bytes)" if size <= copy_encoders_below else
                       f"not copied ({size:,} bytes): expected as `{Path(encoders).resolve() / name}` or under "
                       "`--encoders DIR`, checked by the SHA-256 in bundle.json")
    card = model_card(cfg, source, sum(t.numel() for t in state.values()), dtype, sorted(table), rates, chosen,
                      train, validation, where)
    return bundles.write_bundle(out, config_yaml=config_file.read_text(), state=state, stats=table, sampler=chosen,
                                encoders=Path(encoders), card=card, source=source, control_hz=rates,
                                max_shard_bytes=max_shard_bytes, copy_encoders_below=copy_encoders_below)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, help="a run directory or a checkpoints/step_<N> directory")
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--bundle", type=Path, help="write a policy bundle to this new directory")
    what.add_argument("--out", type=Path, help="write FILE.safetensors and FILE.yaml")
    what.add_argument("--verify", type=Path, help="check a bundle's files against its manifest")
    parser.add_argument("--dtype", choices=sorted(DTYPES), default="bf16")
    parser.add_argument("--encoders", type=Path, help="the frozen encoders (vae/, text_encoder/, tokenizer/)")
    parser.add_argument("--stats", nargs="+", help="normalisation statistics files (default: the config's data.stats)")
    parser.add_argument("--max-shard-size", type=parse_size, default=bundles.DEFAULT_MAX_SHARD_BYTES,
                        help="largest weights file of a bundle (default 5GB)")
    parser.add_argument("--copy-encoders-below", type=parse_size, default=bundles.DEFAULT_COPY_ENCODERS_BELOW,
                        help="copy an encoder component up to this size, else name it by checksum (default 1GB)")
    add_sampler_arguments(parser)  # the bundle's sampler defaults; not given: the run's sampler settings
    args = parser.parse_args(argv)
    if args.checkpoint is None and not args.verify:
        parser.error("--checkpoint is required with --bundle and --out")
    try:
        if args.verify:
            bundles.verify(args.verify)
            print(f"{args.verify}: every file matches bundle.json", file=sys.stderr)
        elif args.out:
            out = export(model_checkpoint(args.checkpoint), args.out, args.dtype)
            print(f"wrote {out}, {out.with_suffix('.yaml')} and {out.with_suffix('.sha256')}", file=sys.stderr)
        else:
            out = export_bundle(args.checkpoint, args.bundle, args.dtype, args.encoders, args.stats,
                                sampler_overrides(args), args.max_shard_size, args.copy_encoders_below)
            print(f"wrote the policy bundle {out}", file=sys.stderr)
    except ValueError as exc:  # BundleError, StatsError, a checkpoint that is not one: named, no traceback
        raise SystemExit(f"error: {exc}") from None


if __name__ == "__main__":
    main()
