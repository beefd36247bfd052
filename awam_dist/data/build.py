"""The resumable, deterministic shard-building loop that every builder in ``tools/`` shares.

A data set directory ``OUT`` holds::

    build.json            the builder's settings, written when the first unit is finished
    encoders/             the tiny frozen encoders when no real ones were given (see encoders.py)
    robot/<unit>.tar      robot clips, one shard per unit
    human/<unit>.tar      human (action-free) clips, one shard per unit
    val/{robot,human}/    held-out units (``Unit.split = "val"``), same layout
    test/robot/           sealed test units (``Unit.split = "test"``), counted apart in report.json
    reports/<unit>.json   written last for a unit: it is finished (counts of its clips and filters)
    stats.json            per-data-set action/state statistics over every training robot shard
    report.json           the sum of the unit reports

A **unit** is a builder's piece of work (e.g. 4 episodes of one task) named ``<prefix>-<index>``;
its samples depend only on the builder's settings and the unit, so a killed build rerun with
the same command skips finished units and produces the same files as an uninterrupted one.
Shards are written under a temporary name and renamed when complete (:class:`ShardWriter`),
the unit report after both, so an interrupted unit is simply redone.

**Parts.** ``--part i/n`` builds only units ``i, i + n, i + 2n, ...`` of the unit list, so n
machines (or GPUs) sharing OUT (or whose OUT directories are copied together afterwards) make
exactly the files of one build: a unit's samples depend only on the settings and the unit, and
``build.json`` leaves the part out. ``stats.json`` and ``report.json`` need every unit: the part
that finishes last writes them, and a final run without ``--part`` (which skips every finished
unit) writes them after a copy-together.

**Retry-friendly.** A rerun with other settings is refused once a unit is finished (its shards
were made with the recorded settings), with the settings that differ named; ``--force`` starts
over (it removes the build's files, nothing else in OUT). A build that finished no unit (it failed
on its first, e.g. on a data set it could not read) leaves no settings behind, so a corrected rerun
into the same OUT just runs, and a leftover ``build.json`` of such a build is replaced with a
warning.

**Safe by default.** Builders refuse tiny random encoders and the toy model's shapes unless
``--toy`` is given (:func:`check_real_build`): shards of a user's data set must fit the run that
will read them, and a paper-size run rejects 64 x 64 toy shards.
"""

from __future__ import annotations

import dataclasses
import io
import json
import logging
import os
import shutil
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from awam_dist.config import ModelConfig
from awam_dist.data.clips import ClipMaker, Episode
from awam_dist.data.encoders import FrozenEncoders
from awam_dist.data.frame_encoder import is_frame_encoder
from awam_dist.data.sampler import HUMAN, ROBOT
from awam_dist.data.shard_format import ShardWriter, iter_shard
from awam_dist.data.stats import compute_stats, write_stats
from awam_dist.files import write_text_atomically

log = logging.getLogger(__name__)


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


BUILD_FILES = ("build.json", "report.json", "stats.json", "reports", "encoders", ROBOT, HUMAN, "val", "test")


def finished_units(out: Path) -> list[Path]:
    return sorted((Path(out) / "reports").glob("*.json"))


def clear_build(out: Path) -> None:
    """Remove a build's files from OUT (module docstring), and nothing else."""
    for name in BUILD_FILES:  # parts of one build may clear at once: what another removed is gone already
        path = Path(out) / name
        if path.is_dir():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)
    for tmp in Path(out).glob("encoders.tmp-*"):
        shutil.rmtree(tmp, ignore_errors=True)


def _changed(out: Path, settings: dict) -> list[str]:
    """The settings that differ from OUT/build.json's (none without one)."""
    path = Path(out) / "build.json"
    if not path.exists():
        return []
    before = json.loads(path.read_text())
    return sorted(k for k in set(before) | set(settings) if before.get(k) != settings.get(k))


def check_settings(out: Path, settings: dict, force: bool = False) -> None:
    """Before a build: refuse one whose settings differ from those OUT's finished units were built with; with
    ``force`` start over; a build that finished no unit is replaced (module docstring). Writes nothing:
    :func:`build` records the settings when a unit is finished."""
    out, settings = Path(out), json.loads(json.dumps(settings))
    if force:
        clear_build(out)
        return
    changed = _changed(out, settings)
    if not changed:
        return
    before = json.loads((out / "build.json").read_text())
    if finished_units(out):
        raise SettingsChanged(f"{out} was built with other settings ({', '.join(changed)} differ: "
                              f"{ {k: before.get(k) for k in changed} } before); use another --out, or --force to "
                              "start over")
    log.warning("%s: a build with other settings (%s) finished no unit; starting over with these", out,
                ", ".join(changed))
    clear_build(out)


def record_settings(out: Path, settings: dict) -> None:
    """Write OUT/build.json once a unit is finished; refuse settings that differ from a recorded one (another part
    of the build, started with other settings)."""
    settings = json.loads(json.dumps(settings))
    changed = _changed(out, settings)
    if changed:
        raise SettingsChanged(f"{out}: another run recorded other settings ({', '.join(changed)} differ) while this "
                              "one built; use another --out")
    if not (Path(out) / "build.json").exists():
        write_text_atomically(Path(out) / "build.json", json.dumps(settings, indent=1))


class BuildRefused(ValueError):
    """Problems a builder found in what a data set's metadata declares, before any work: one line each."""

    def __init__(self, problems: list[str]):
        super().__init__("\n".join(problems))
        self.problems = list(problems)


USER_ERRORS = (BuildRefused, SettingsChanged)  # what tools/cli.py prints as one line per problem, no traceback


class UnsafeBuild(SystemExit):
    """A build without ``--toy`` that would make toy data (tiny random encoders or toy shapes)."""


def toy_shapes(cfg: ModelConfig) -> bool:
    """Whether the model has the toy configuration's frame size and latent layout (configs/model/toy.yaml)."""
    return (cfg.image_height, cfg.image_width) == (64, 64) or cfg.latent_channels != 48 or cfg.world.text_dim != 4096


def check_real_build(args, cfg: ModelConfig) -> None:
    """Without ``args.toy``, refuse tiny random encoders and toy shapes with an error that says what to pass."""
    if getattr(args, "toy", False):
        return
    problems = []
    if not (args.vae and args.text_encoder):
        problems.append("no frozen encoders were given (pass --vae DIR --text-encoder DIR [--tokenizer DIR]: a "
                        "local diffusers AutoencoderKLWan and a transformers UMT5EncoderModel, e.g. "
                        "Wan2.2-TI2V-5B-Diffusers/vae and .../text_encoder)")
    if toy_shapes(cfg):
        problems.append(f"the model config has toy shapes ({cfg.image_height} x {cfg.image_width} frames, "
                        f"{cfg.latent_channels} latent channels, text width {cfg.world.text_dim}; pass --config "
                        "configs/stage1_paper.yaml or the run config that will train on these shards)")
    if problems:
        raise UnsafeBuild("refusing to build toy data without --toy: " + "; ".join(problems)
                          + ". Add --toy for tiny random encoders and toy shapes (tests, demos).")


def parse_part(text: str | None) -> tuple[int, int] | None:
    """``"i/n"`` -> (i, n) with 0 <= i < n; None stays None."""
    if text is None:
        return None
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise ValueError(f"--part must look like i/n (e.g. 0/4), got {text!r}") from None
    if not 0 <= i < n:
        raise ValueError(f"--part {text}: need 0 <= i < n")
    return i, n


def add_encoder_arguments(parser) -> None:
    """The command-line options every builder takes for the frozen encoders (see :func:`frozen_encoders`),
    ``--part i/n`` and ``--force`` (see the module docstring)."""
    parser.add_argument("--part", help="build only part i of n (i/n, 0-based): units i, i+n, ... (see data/build.py)")
    parser.add_argument("--vae", help="local diffusers AutoencoderKLWan directory (default: tiny random encoders)")
    parser.add_argument("--text-encoder", help="local transformers UMT5EncoderModel directory (with --vae)")
    parser.add_argument("--tokenizer", help="local tokenizer directory (default: --text-encoder)")
    parser.add_argument("--device", default="cpu", help="where the encoders run")
    parser.add_argument("--force", action="store_true", help="start over: remove OUT's build files first")


def finish_encoder_arguments(parser, args, configs: Path) -> None:
    """After parsing: ``--config`` defaults to ``configs``' stage1_paper.yaml (stage1_toy.yaml with ``--toy``),
    ``--part`` becomes (i, n) or a usage error, and ``--force`` with ``--part`` is refused (parts would remove each
    other's work)."""
    if args.config is None:
        args.config = Path(configs) / ("stage1_toy.yaml" if args.toy else "stage1_paper.yaml")
    try:
        args.part = parse_part(args.part)
    except ValueError as exc:
        parser.error(str(exc))
    if getattr(args, "force", False) and args.part is not None:
        parser.error("--force starts the whole build over: run it once without --part, then the parts")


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
                    tokenizer: str | None = None, device: str = "cpu",
                    calibration_frames: Callable[[], np.ndarray] | None = None) -> FrozenEncoders:
    """Real encoders from local paths when given; else the tiny ones, created once and saved in OUT/encoders.

    With ``calibration_frames`` (a callable giving uint8 frames ``[N, H, W, 3]`` of the training split) the tiny
    set's video encoder is the frozen EfficientNet-Lite0 (:meth:`FrozenEncoders.with_frame_encoder`) instead."""
    if vae or text_encoder:
        if not (vae and text_encoder):
            raise ValueError("give both --vae and --text-encoder (or neither, for the tiny random encoders)")
        return FrozenEncoders.from_pretrained(cfg, vae, text_encoder, tokenizer, device)
    saved = out / "encoders"
    if (saved / "tokenizer").is_dir():
        found, wanted = is_frame_encoder(saved / "vae"), calibration_frames is not None
        if found == wanted:
            return FrozenEncoders.load(saved, cfg, device)
        # build.json comes with the first finished unit, so this is a build that finished none: replaced
        kinds = {True: "a frame encoder", False: "the tiny random VAE"}
        log.warning("%s holds %s, this build asks for %s; replacing them (no unit was finished)", saved,
                    kinds[found], kinds[wanted])
        shutil.rmtree(saved)
    if calibration_frames is None:
        encoders = FrozenEncoders.tiny(cfg, seed)
    else:
        encoders = FrozenEncoders.with_frame_encoder(cfg, calibration_frames(), seed)
    tmp = out / f"encoders.tmp-{os.getpid()}"  # parts of one build may start at once: the same encoders
    encoders.save(tmp)
    try:
        tmp.rename(saved)
    except OSError:  # another part saved them first
        shutil.rmtree(tmp)
        return FrozenEncoders.load(saved, cfg, device)
    return encoders


def build(out: str | Path, units: list[Unit], episodes: Callable[[Unit], Iterable[tuple[Episode, list[int]]]],
          maker: ClipMaker, settings: dict, desc: str = "building", part: tuple[int, int] | None = None) -> dict:
    """Make every unfinished unit's shards (of ``part`` (i, n) only, if given), then, once every unit is
    finished, the statistics and the report; returns the report (or, for a part whose build is not
    finished yet, ``{"part": [i, n], "units": ..., "pending": units left to other parts}``). ``settings``
    (checked by :func:`check_settings` before) go into OUT/build.json when the first unit is finished.

    ``episodes(unit)`` yields ``(episode, current frames)`` pairs; their clips go into the unit's
    ``robot/`` or ``human/`` shard by the episode's kind.
    """
    out = Path(out)
    (out / "reports").mkdir(parents=True, exist_ok=True)
    if finished_units(out):
        record_settings(out, settings)
    mine = units if part is None else units[part[0]::part[1]]
    todo = [u for u in mine if not (out / "reports" / f"{u.name}.json").exists()]
    bar = tqdm(total=len(mine), initial=len(mine) - len(todo), desc=desc, unit="unit")
    for unit in todo:
        before_counts, before_invalid = maker.counts.as_dict(), maker.invalid_fields
        before_shake = dict(maker.shake_from)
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
        report["shake_from"] = {k: v - before_shake[k] for k, v in maker.shake_from.items()}
        write_text_atomically(out / "reports" / f"{unit.name}.json", json.dumps(report, indent=1))
        record_settings(out, settings)
        bar.update(1)
        bar.set_postfix(robot=report["samples"][ROBOT], human=report["samples"][HUMAN])
    bar.close()
    pending = [u.name for u in units if not (out / "reports" / f"{u.name}.json").exists()]
    if pending:
        return {"part": list(part), "units": len(mine), "pending": len(pending)}
    write_stats(out / "stats.json", robot_stats(sorted((out / ROBOT).glob("*.tar"))))
    return write_report(out, units)


def robot_stats(shards: list[Path]) -> dict[str, dict]:
    """Per-data-set statistics of the raw state/action members of robot shards (data set from meta.json), with the
    data set's layout (meta.json ``layout``) where its builder mapped the source's vectors."""
    state: dict[str, list] = {}
    action: dict[str, list] = {}
    layouts: dict[str, dict | None] = {}
    for shard in shards:
        for _, key, members, error in iter_shard(str(shard)):
            if error or not members or not {"meta.json", "state.npy", "action.npy"} <= members.keys():
                raise ValueError(f"robot shard {shard}: sample {key} is incomplete ({error or 'members missing'})")
            meta = json.loads(members["meta.json"])
            dataset = meta["dataset"]
            if layouts.setdefault(dataset, meta.get("layout")) != meta.get("layout"):
                raise ValueError(f"robot shard {shard}: sample {key} of data set '{dataset}' has another state/action "
                                 "layout than the data set's other samples; build each layout as its own data set")
            state.setdefault(dataset, []).append(np.load(io.BytesIO(members["state.npy"]), allow_pickle=False))
            action.setdefault(dataset, []).append(np.load(io.BytesIO(members["action.npy"]), allow_pickle=False))
    return {name: {**compute_stats(np.stack(action[name]), np.stack(state[name])),
                   **({"layout": layouts[name]} if layouts[name] else {})} for name in sorted(state)}


def write_report(out: Path, units: list[Unit]) -> dict:
    """OUT/report.json: the sums of the unit reports, the sealed test units' under ``test`` (the data set's own counts
    stay those of its training and held-out units)."""
    sealed = [u for u in units if u.split == "test"]
    total = _sum_reports(out, [u for u in units if u.split != "test"])
    if sealed:
        total["test"] = _sum_reports(out, sealed)
    write_text_atomically(out / "report.json", json.dumps(total, indent=1))
    return total


def _sum_reports(out: Path, units: list[Unit]) -> dict:
    total = {"units": len(units), "episodes": 0, "samples": {ROBOT: 0, HUMAN: 0}, "filters": {}, "invalid_fields": 0,
             "shake_from": {"camera": 0, "frames": 0}}
    for unit in units:
        report = json.loads((out / "reports" / f"{unit.name}.json").read_text())
        total["episodes"] += report["episodes"]
        total["invalid_fields"] += report["invalid_fields"]
        for kind in (ROBOT, HUMAN):
            total["samples"][kind] += report["samples"][kind]
        for k, v in report["filters"].items():
            total["filters"][k] = total["filters"].get(k, 0) + v
        for k, v in report.get("shake_from", {}).items():  # a unit report from before it was counted has none
            total["shake_from"][k] = total["shake_from"].get(k, 0) + v
    return total
