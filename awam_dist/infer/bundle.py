"""Policy bundles: one directory holding everything a robot machine needs to serve a trained policy.

    DIR/
      bundle.json                     manifest: format, source run and step, weights, data sets, encoders, checksums
      README.md                       model card: how the policy was trained and how to serve it
      config.yaml                     the resolved training config
      model.safetensors               weights, or above ``max_shard_bytes``: model-00001-of-0000N.safetensors ...
      model.safetensors.index.json    ... and Hugging Face's index {"metadata": {"total_size"}, "weight_map"}
      stats.json                      normalisation statistics of the data sets it was trained on
      sampler.json                    sampler defaults (awam_dist.infer.sampler.SamplerConfig)
      encoders/{vae,text_encoder,tokenizer}/   the frozen encoders that were copied

Nothing in a bundle points back at the training machine, except the frozen encoders too large to
copy (real Wan2.2 VAE and umT5-XXL): those are named in the manifest with every file's size and
SHA-256, and found at load time under a directory given (``--encoders``: a diffusers
Wan2.2-TI2V-5B checkout has the same ``vae/``, ``text_encoder/``, ``tokenizer/`` layout) or at
their original path; a file that is missing or differs is an error naming it. Every file of the
bundle itself has its SHA-256 in the manifest too, and :meth:`Bundle.open` checks them all
(``verify=False``: sizes only), so a policy server refuses a damaged bundle at start-up.

:func:`write_bundle` writes into a temporary sibling directory and renames it into place, so an
interrupted export leaves no half bundle; it refuses to replace a non-empty directory.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from awam_dist.config import Config, load_config
from awam_dist.data.encoders import RANDOM_MARK
from awam_dist.data.stats import STATS_FORMAT, load_stats
from awam_dist.files import sha256_digest as sha256
from awam_dist.infer.sampler import SamplerConfig

FORMAT = "awam_dist.policy_bundle/1"
MANIFEST = "bundle.json"
CARD = "README.md"
CONFIG = "config.yaml"
STATS = "stats.json"
SAMPLER = "sampler.json"
WEIGHTS = "model.safetensors"
INDEX = "model.safetensors.index.json"
ENCODERS = "encoders"
COMPONENTS = ("vae", "text_encoder", "tokenizer")
DEFAULT_MAX_SHARD_BYTES = 5 * 10**9  # "5GB", Hugging Face's default shard size
DEFAULT_COPY_ENCODERS_BELOW = 10**9  # per component: tiny encoders travel, Wan2.2's VAE and umT5-XXL do not


class BundleError(ValueError):
    """A bundle that cannot be written or read; the message names the file."""


def is_bundle(path: str | Path) -> bool:
    return (Path(path) / MANIFEST).is_file()


def _file_entries(root: Path) -> dict[str, dict]:
    """``{relative path: {bytes, sha256}}`` of every file under ``root``."""
    return {str(p.relative_to(root)): {"bytes": p.stat().st_size, "sha256": sha256(p)}
            for p in sorted(root.rglob("*")) if p.is_file()}


# Weights


def save_weights(state: dict[str, torch.Tensor], directory: Path, max_shard_bytes: int) -> list[str]:
    """Write ``state`` as one safetensors file, or shards of at most ``max_shard_bytes`` plus an index.

    Tensors go in name order; one larger than the limit gets a shard of its own.
    """
    if max_shard_bytes <= 0:
        raise BundleError(f"max_shard_bytes must be positive, got {max_shard_bytes}")
    shards: list[dict[str, torch.Tensor]] = [{}]
    size = 0
    for name in sorted(state):
        tensor = state[name].contiguous()
        nbytes = tensor.numel() * tensor.element_size()
        if shards[-1] and size + nbytes > max_shard_bytes:
            shards.append({})
            size = 0
        shards[-1][name] = tensor
        size += nbytes
    metadata = {"format": "pt"}
    if len(shards) == 1:
        save_file(shards[0], str(directory / WEIGHTS), metadata=metadata)
        return [WEIGHTS]
    names = [f"model-{i + 1:05d}-of-{len(shards):05d}.safetensors" for i in range(len(shards))]
    weight_map = {}
    for name, shard in zip(names, shards):
        save_file(shard, str(directory / name), metadata=metadata)
        weight_map.update(dict.fromkeys(shard, name))
    total = sum(t.numel() * t.element_size() for t in state.values())
    (directory / INDEX).write_text(json.dumps({"metadata": {"total_size": total}, "weight_map": weight_map}, indent=1))
    return [*names, INDEX]


def load_weights(directory: Path) -> dict[str, torch.Tensor]:
    """The parameters of :func:`save_weights`' files (one file, or the shards its index names)."""
    if (directory / INDEX).is_file():
        try:
            weight_map = json.loads((directory / INDEX).read_text())["weight_map"]
        except (ValueError, KeyError, TypeError) as exc:
            raise BundleError(f"{directory / INDEX} is not a safetensors index: {exc}") from None
        state: dict[str, torch.Tensor] = {}
        for file in sorted(set(weight_map.values())):
            part = load_file(str(directory / file))
            unexpected = sorted(k for k in part if weight_map.get(k) != file)
            if unexpected:
                raise BundleError(f"{directory / file} holds tensors its index does not give it: {unexpected[:5]}")
            state.update(part)
        missing = sorted(set(weight_map) - set(state))
        if missing:
            raise BundleError(f"the shards in {directory} lack tensors their index names: {missing[:5]}")
        return state
    if (directory / WEIGHTS).is_file():
        return load_file(str(directory / WEIGHTS))
    raise BundleError(f"{directory} has neither {WEIGHTS} nor {INDEX}")


# Writing


def _component_size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def write_bundle(out: str | Path, *, config_yaml: str, state: dict[str, torch.Tensor], stats: dict[str, dict],
                 sampler: SamplerConfig, encoders: Path, card: str, source: dict, control_hz: dict[str, float],
                 max_shard_bytes: int = DEFAULT_MAX_SHARD_BYTES,
                 copy_encoders_below: int = DEFAULT_COPY_ENCODERS_BELOW) -> Path:
    """Write a bundle at ``out`` (see the module docstring); returns ``out``.

    ``stats`` is ``{data set: entry}`` as :func:`awam_dist.data.stats.load_stats` returns it,
    ``encoders`` the directory with ``vae/``, ``text_encoder/``, ``tokenizer/``, ``source`` what
    the manifest records of the checkpoint (run dir, step, dtype, ...), ``control_hz`` the data
    sets' frame rates, ``card`` the README text.
    """
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise BundleError(f"{out} exists and is not an empty directory; choose a new bundle directory")
    missing = [c for c in COMPONENTS if not (encoders / c).is_dir()]
    if missing:
        raise BundleError(f"the encoders directory {encoders} lacks {missing}")
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        (tmp / CONFIG).write_text(config_yaml)
        weights = save_weights(state, tmp, max_shard_bytes)
        (tmp / STATS).write_text(json.dumps({"normalization": STATS_FORMAT, "datasets": stats}, indent=1))
        (tmp / SAMPLER).write_text(json.dumps(asdict(sampler), indent=1))
        components = {}
        for name in COMPONENTS:
            path = encoders / name
            copied = _component_size(path) <= copy_encoders_below
            files = _file_entries(path)
            if copied:
                shutil.copytree(path, tmp / ENCODERS / name)
            components[name] = {"copied": copied, "files": files,
                                **({} if copied else {"source": str(path.resolve())})}
        random = (encoders / RANDOM_MARK).is_file()
        if random:
            (tmp / ENCODERS).mkdir(exist_ok=True)
            shutil.copyfile(encoders / RANDOM_MARK, tmp / ENCODERS / RANDOM_MARK)
        (tmp / CARD).write_text(card)
        manifest = {
            "format": FORMAT,
            "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "source": source,
            "weights": weights,
            "parameters": sum(t.numel() for t in state.values()),
            "datasets": sorted(stats),
            "control_hz": control_hz,
            "encoders": {"random": random, "components": components},
            "files": _file_entries(tmp),
        }
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1))
        if out.exists():
            out.rmdir()  # empty, checked above
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


# Reading


def file_problems(root: Path, files: dict[str, dict], hashes: bool) -> list[str]:
    """One line per file under ``root`` that is missing or differs from its manifest entry (size, SHA-256)."""
    problems = []
    for rel, entry in files.items():
        path = root / rel
        if not path.is_file():
            problems.append(f"{path} is missing")
        elif path.stat().st_size != entry["bytes"]:
            problems.append(f"{path} has {path.stat().st_size} bytes, the manifest {entry['bytes']}")
        elif hashes and sha256(path) != entry["sha256"]:
            problems.append(f"{path} does not have the SHA-256 the manifest records ({entry['sha256']})")
    return problems


def _check_files(root: Path, files: dict[str, dict], what: str, hashes: bool) -> None:
    problems = file_problems(root, files, hashes)
    if problems:
        raise BundleError(f"{what}: " + "; ".join(problems))


@dataclass
class Bundle:
    """A bundle directory, read: its manifest and config; weights, statistics and encoders on demand."""

    root: Path
    manifest: dict
    cfg: Config
    hashed: bool = False  # every file of the manifest, the copied encoders' too, was checked by its SHA-256

    @classmethod
    def open(cls, root: str | Path, verify: bool = True) -> Bundle:
        """Read a bundle, every file checked against the manifest's SHA-256 (``verify``; sizes only without)."""
        root = Path(root)
        try:
            manifest = json.loads((root / MANIFEST).read_text())
        except (OSError, ValueError) as exc:
            raise BundleError(f"{root / MANIFEST} is not readable: {exc}") from None
        if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
            raise BundleError(f"{root / MANIFEST} is not a policy bundle manifest of format {FORMAT}")
        _check_files(root, manifest["files"], f"bundle {root}", hashes=verify)
        return cls(root, manifest, load_config(root / CONFIG), hashed=verify)

    def weights(self) -> dict[str, torch.Tensor]:
        return load_weights(self.root)

    def stats(self) -> dict[str, dict]:
        return load_stats(self.root / STATS)

    def sampler(self) -> SamplerConfig:
        return SamplerConfig(**json.loads((self.root / SAMPLER).read_text()))

    @property
    def random_encoders(self) -> bool:
        return bool(self.manifest["encoders"]["random"])

    def encoder_paths(self, search: str | Path | None = None) -> dict[str, Path]:
        """``{component: directory}``, each checked file by file against the manifest's sizes and SHA-256.

        Copied components are in the bundle; the others are looked for in ``search/<component>``,
        then at the path they were exported from.
        """
        paths = {}
        for name, entry in self.manifest["encoders"]["components"].items():
            if entry["copied"]:
                candidates = [self.root / ENCODERS / name]
            else:
                candidates = [Path(search) / name] if search else []
                candidates.append(Path(entry["source"]))
            problems = []
            for path in candidates:
                try:  # a copied component's files are the bundle's own: hashed already when it opened
                    _check_files(path, entry["files"], f"encoder {name}", hashes=not (entry["copied"] and self.hashed))
                except BundleError as exc:
                    problems.append(str(exc))
                    continue
                paths[name] = path
                break
            else:
                hint = "" if entry["copied"] else " (the bundle names it by checksum: pass --encoders DIR holding " \
                                                  f"{name}/ as exported)"
                raise BundleError(f"no valid copy of the frozen encoder '{name}'{hint}: {'; '.join(problems)}")
        return paths


def verify(root: str | Path) -> None:
    """Check every file of a bundle against its SHA-256 in the manifest (BundleError naming the first bad one)."""
    Bundle.open(root, verify=True)
