"""The resumable, deterministic shard-building loop that every builder in ``tools/`` shares.

A data set directory ``OUT`` holds::

    build.json            the builder's settings (a rerun with other settings is refused)
    encoders/             the tiny frozen encoders when no real ones were given (see encoders.py)
    robot/<unit>.tar      robot clips, one shard per unit
    human/<unit>.tar      human (action-free) clips, one shard per unit
    val/{robot,human}/    held-out units (``Unit.split = "val"``), same layout
    reports/<unit>.json   written last for a unit: it is finished (counts of its clips and filters)
    stats.json            per-data-set action/state statistics over every training robot shard
    report.json           the sum of the unit reports

A **unit** is a builder's piece of work (e.g. 4 episodes of one task) named ``<prefix>-<index>``;
its samples depend only on the builder's settings and the unit, so a killed build rerun with
the same command skips finished units and produces the same files as an uninterrupted one.
Shards are written under a temporary name and renamed when complete (:class:`ShardWriter`),
the unit report after both, so an interrupted unit is simply redone.
"""

from __future__ import annotations

import dataclasses
import io
import json
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from awam_dist.config import ModelConfig
from awam_dist.data.clips import ClipMaker, Episode
from awam_dist.data.encoders import FrozenEncoders
from awam_dist.data.sampler import HUMAN, ROBOT
from awam_dist.data.shards import ShardWriter, compute_stats, iter_shard, write_stats
from awam_dist.files import write_text_atomically


@dataclass(frozen=True)
class Unit:
    prefix: str  # no '.', e.g. a task name
    index: int
    work: Any = None  # what the builder needs to make the unit's episodes
    split: str = ""  # "" (training) or e.g. "val": its shards go under OUT/<split>/

    @property
    def name(self) -> str:
        return f"{self.split + '-' if self.split else ''}{self.prefix}-{self.index:06d}"

    def directory(self, out: Path, kind: str) -> Path:
        return out / self.split / kind if self.split else out / kind


class SettingsChanged(ValueError):
    """OUT was built with other settings; mixing the two would make an inconsistent data set."""


def check_settings(out: Path, settings: dict) -> None:
    """Record the settings on the first run; refuse a rerun whose settings differ."""
    path = out / "build.json"
    settings = json.loads(json.dumps(settings))
    if path.exists():
        before = json.loads(path.read_text())
        changed = sorted(k for k in set(before) | set(settings) if before.get(k) != settings.get(k))
        if changed:
            raise SettingsChanged(f"{out} was built with other settings ({', '.join(changed)} differ: "
                                  f"{ {k: before.get(k) for k in changed} } before); use another --out")
        return
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomically(path, json.dumps(settings, indent=1))


def add_encoder_arguments(parser) -> None:
    """The command-line options every builder takes for the frozen encoders (see :func:`frozen_encoders`)."""
    parser.add_argument("--vae", help="local diffusers AutoencoderKLWan directory (default: tiny random encoders)")
    parser.add_argument("--text-encoder", help="local transformers UMT5EncoderModel directory (with --vae)")
    parser.add_argument("--tokenizer", help="local tokenizer directory (default: --text-encoder)")
    parser.add_argument("--device", default="cpu", help="where the encoders run")


def shape_settings(cfg) -> dict:
    """What of a run config (``Config``) the built samples depend on: the model's shapes and the target settings."""
    m = cfg.model
    return {"model": {"image": [m.image_height, m.image_width],
                      "latent": [m.latent_channels, m.latent_height, m.latent_width],
                      "history_frames": m.history_frames, "max_text_tokens": m.max_text_tokens,
                      "text_dim": m.world.text_dim, "state_dim": m.action.state_dim,
                      "action_dim": m.action.action_dim, "chunk": m.action.chunk},
            "targets": dataclasses.asdict(cfg.data.targets)}


def frozen_encoders(out: Path, cfg: ModelConfig, seed: int, vae: str | None = None, text_encoder: str | None = None,
                    tokenizer: str | None = None, device: str = "cpu") -> FrozenEncoders:
    """Real encoders from local paths when given; else the tiny ones, created once and saved in OUT/encoders."""
    if vae or text_encoder:
        if not (vae and text_encoder):
            raise ValueError("give both --vae and --text-encoder (or neither, for the tiny random encoders)")
        return FrozenEncoders.from_pretrained(cfg, vae, text_encoder, tokenizer, device)
    saved = out / "encoders"
    if (saved / "tokenizer").is_dir():
        return FrozenEncoders.load(saved, cfg, device)
    encoders = FrozenEncoders.tiny(cfg, seed)
    tmp = out / "encoders.tmp"
    encoders.save(tmp)
    tmp.rename(saved)
    return encoders


def build(out: str | Path, units: list[Unit], episodes: Callable[[Unit], Iterable[tuple[Episode, list[int]]]],
          maker: ClipMaker, desc: str = "building") -> dict:
    """Make every unfinished unit's shards, then the statistics and the report; returns the report.

    ``episodes(unit)`` yields ``(episode, current frames)`` pairs; their clips go into the unit's
    ``robot/`` or ``human/`` shard by the episode's kind.
    """
    out = Path(out)
    (out / "reports").mkdir(parents=True, exist_ok=True)
    todo = [u for u in units if not (out / "reports" / f"{u.name}.json").exists()]
    bar = tqdm(total=len(units), initial=len(units) - len(todo), desc=desc, unit="unit")
    for unit in todo:
        before_counts, before_invalid = maker.counts.as_dict(), maker.invalid_fields
        writers = {kind: ShardWriter(unit.directory(out, kind) / f"{unit.prefix}-%06d.tar", max_samples=10 ** 9,
                                     start_index=unit.index) for kind in (ROBOT, HUMAN)}
        report = {"episodes": 0, "samples": {ROBOT: 0, HUMAN: 0}, "meta": []}
        for episode, currents in episodes(unit):
            report["episodes"] += 1
            if episode.meta:
                report["meta"].append({"episode": episode.name, **episode.meta})
            for key, sample in maker.samples(episode, currents):
                writers[episode.kind].write(key, sample)
                report["samples"][episode.kind] += 1
        for writer in writers.values():
            writer.close()
        after = maker.counts.as_dict()
        report["filters"] = {k: after[k] - before_counts.get(k, 0) for k in after}
        report["invalid_fields"] = maker.invalid_fields - before_invalid
        write_text_atomically(out / "reports" / f"{unit.name}.json", json.dumps(report, indent=1))
        bar.update(1)
        bar.set_postfix(robot=report["samples"][ROBOT], human=report["samples"][HUMAN])
    bar.close()
    write_stats(out / "stats.json", robot_stats(sorted((out / ROBOT).glob("*.tar"))))
    return write_report(out, units)


def robot_stats(shards: list[Path]) -> dict[str, dict]:
    """Per-data-set statistics of the raw state/action members of robot shards (data set from meta.json)."""
    state: dict[str, list] = {}
    action: dict[str, list] = {}
    for shard in shards:
        for _, key, members, error in iter_shard(str(shard)):
            if error or not members or not {"meta.json", "state.npy", "action.npy"} <= members.keys():
                raise ValueError(f"robot shard {shard}: sample {key} is incomplete ({error or 'members missing'})")
            dataset = json.loads(members["meta.json"])["dataset"]
            state.setdefault(dataset, []).append(np.load(io.BytesIO(members["state.npy"]), allow_pickle=False))
            action.setdefault(dataset, []).append(np.load(io.BytesIO(members["action.npy"]), allow_pickle=False))
    return {name: compute_stats(np.stack(action[name]), np.stack(state[name])) for name in sorted(state)}


def write_report(out: Path, units: list[Unit]) -> dict:
    total = {"units": len(units), "episodes": 0, "samples": {ROBOT: 0, HUMAN: 0}, "filters": {}, "invalid_fields": 0}
    for unit in units:
        report = json.loads((out / "reports" / f"{unit.name}.json").read_text())
        total["episodes"] += report["episodes"]
        total["invalid_fields"] += report["invalid_fields"]
        for kind in (ROBOT, HUMAN):
            total["samples"][kind] += report["samples"][kind]
        for k, v in report["filters"].items():
            total["filters"][k] = total["filters"].get(k, 0) + v
    write_text_atomically(out / "report.json", json.dumps(total, indent=1))
    return total
