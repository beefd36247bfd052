"""A checkpoint's ``complete.json`` and the checks against it: is a checkpoint whole, and is its content what was
written (docs/engine.md, "Content digests"); the same for an exported ``.safetensors`` and its ``FILE.sha256``.

``complete.json`` is written last, by rank 0, once every rank has written: the step, the world size, and for
every file its size, its XXH3-128 digest (taken while it was written, :mod:`awam_dist.distributed.digests`)
and the rank that wrote it, then a digest of all that. A check reads files in shares: rank r of n checks the
files whose writer is r modulo n, and every rank checks the metadata that every rank reads.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import torch.distributed as dist
import torch.distributed.checkpoint as dcp

from awam_dist.distributed.digests import ALGORITHM, bytes_digest, collect_rank_digests
from awam_dist.files import sha256_digest, write_text_atomically
from awam_dist.files import xxh3_digest as file_digest

log = logging.getLogger(__name__)

COMPLETE = "complete.json"
SELF_DIGEST = "digest"  # complete.json's digest of the rest of its content


def completeness_problem(path: Path) -> str | None:
    """Why ``path`` is not a complete checkpoint, or None if it is."""
    marker = path / COMPLETE
    if not marker.is_file():
        return f"{COMPLETE} is missing (the save did not finish)"
    try:
        meta = json.loads(marker.read_text())
        files = meta["files"]
    except (ValueError, KeyError, TypeError) as exc:
        return f"{COMPLETE} is unreadable ({exc})"
    for name, size in files.items():
        f = path / name
        if not f.is_file():
            return f"{name} is missing"
        if f.stat().st_size != size:
            return f"{name} has {f.stat().st_size} bytes, {size} were written"
    return None


def _canonical(meta: dict) -> bytes:
    """complete.json's content without its own digest, in one byte form."""
    return json.dumps({k: v for k, v in meta.items() if k != SELF_DIGEST}, sort_keys=True).encode()


def is_data_file(name: str) -> bool:
    """DCP's data files: the bulk of a checkpoint, verified while they load (:meth:`Checkpointer.load`)."""
    return name.endswith(".distcp")


def content_problems(path: Path, rank: int = 0, world_size: int = 1, part: str = "all") -> list[str] | None:
    """What is wrong with checkpoint ``path``, one line per bad file, in the share of its files that ``rank`` of
    ``world_size`` checks: the files that rank wrote (``writer % world_size``; at another world size, shares of
    about that size) and, on every rank, the metadata every rank reads (``complete.json``, ``.metadata``).
    ``part``: "shared" checks complete.json and every file but DCP's data files, "data" only those, "all" both.
    [] when sound; None when it carries no digests (written before they were recorded: only sizes are checked).
    """
    problem = completeness_problem(path)
    if problem:
        return [problem]
    meta = read_meta(path)
    if "digests" not in meta:
        return None
    try:
        if meta.get(SELF_DIGEST) != bytes_digest(_canonical(meta)):
            return [f"{COMPLETE}: its content does not match the digest it records (the file is damaged)"]
        digests, writers = meta["digests"]["files"], meta["digests"]["writers"]
        unhashed = sorted(meta["files"].keys() - digests.keys())
    except (AttributeError, KeyError, TypeError) as exc:
        return [f"{COMPLETE}: malformed digests ({type(exc).__name__}: {exc})"]
    problems = [f"{name}: {COMPLETE} records its size but no digest" for name in unhashed]
    for name in sorted(digests):
        if (part == "shared" and is_data_file(name)) or (part == "data" and not is_data_file(name)):
            continue
        if name == ".metadata" or writers.get(name, 0) % world_size == rank:
            try:
                found = file_digest(path / name)
            except OSError as exc:
                problems.append(f"{name}: unreadable ({exc})")
                continue
            if found != digests[name]:
                problems.append(f"{name}: its content differs from the {meta['digests']['algorithm']} digest "
                                f"written with it (damaged since the save)")
    return problems


def agreed_problems(path: Path, mine: list[str] | None, rank: int, world_size: int, warn: bool = True) -> list[str]:
    """Every rank's :func:`content_problems` of ``path`` on every rank (a collective when a process group
    exists), each as ``path/file: reason``; a checkpoint without digests counts as sound (``warn``: says so)."""
    shares = [mine]
    if world_size > 1 and dist.is_initialized():
        shares = [None] * world_size
        dist.all_gather_object(shares, mine)
    if all(share is None for share in shares):
        if rank == 0 and warn:
            log.warning("checkpoint %s has no content digests (written before they were recorded): only its file "
                        "sizes are checked", path)
        return []
    return [f"{path / line}" for line in sorted({line for share in shares for line in share or ()})]


def verify_checkpoint(path: Path, rank: int = 0, world_size: int = 1, part: str = "all") -> list[str]:
    """:func:`content_problems` of the whole checkpoint (or a ``part`` of it), checked by ``world_size`` ranks
    together: every rank gets every problem."""
    return agreed_problems(path, content_problems(path, rank, world_size, part), rank, world_size)


class DamagedCheckpoint(RuntimeError):
    """A checkpoint whose files differ from their digests (found while it loaded); ``problems`` name them."""

    def __init__(self, path: Path, problems: list[str]):
        super().__init__(f"checkpoint {path} is damaged: " + "; ".join(problems))
        self.path, self.problems = path, problems


def seal(meta: dict) -> dict:
    """complete.json's content with its own digest (of everything else in it)."""
    return {**{k: v for k, v in meta.items() if k != SELF_DIGEST}, SELF_DIGEST: bytes_digest(_canonical(meta))}


def write_complete(directory: Path, step: int, world_size: int, score: dict | None = None) -> dict:
    """Write ``complete.json`` into a checkpoint directory every rank has written: the size and digest of every
    file (the ranks' digests of what they wrote, collected; the rest hashed here) and the writing rank of each."""
    digests, writers = collect_rank_digests(directory)
    files = {str(p.relative_to(directory)): p.stat().st_size for p in sorted(directory.rglob("*")) if p.is_file()}
    expected = dcp_files(directory)
    if not expected <= files.keys():  # another rank's files not visible here: not a shared file system?
        raise RuntimeError(f"checkpoint {directory} lacks {sorted(expected - files.keys())} that its metadata "
                           f"names; run.dir must be on a file system that every rank shares")
    for name in sorted(files.keys() - digests.keys()):  # what rank 0 wrote after DCP (config.yaml, init.json)
        digests[name], writers[name] = file_digest(directory / name), 0
    meta = {"step": step, "world_size": world_size, "files": files,
            "digests": {"algorithm": ALGORITHM, "files": digests, "writers": writers}}
    if score is not None:
        meta["score"] = score
    meta = seal(meta)
    write_text_atomically(directory / COMPLETE, json.dumps(meta, indent=1))
    return meta


def dcp_files(path: Path) -> set[str]:
    """The files a DCP checkpoint's metadata refers to (its .metadata and every rank's data files)."""
    storage = dcp.FileSystemReader(str(path)).read_metadata().storage_data
    return {".metadata"} | {info.relative_path for info in storage.values()}


def read_meta(path: Path) -> dict:
    return json.loads((path / COMPLETE).read_text())


def refuse_damaged(path: Path) -> None:
    """ValueError naming every file of checkpoint ``path`` whose content differs from its digest (all checked here,
    in one process)."""
    problems = verify_checkpoint(path)
    if problems:
        raise ValueError(f"checkpoint {path} is damaged: " + "; ".join(problems))


EXPORT_DIGESTS = ".sha256"  # beside FILE.safetensors: FILE.sha256, in `sha256sum -c` format


def write_export_digests(weights: Path, *others: Path) -> Path:
    """``FILE.sha256`` beside an exported ``FILE.safetensors``: the SHA-256 of it and of ``others`` (its config)."""
    lines = [f"{sha256_digest(f)}  {f.name}\n" for f in (weights, *others)]
    out = weights.with_suffix(EXPORT_DIGESTS)
    write_text_atomically(out, "".join(lines))
    return out


def export_problems(weights: Path) -> list[str] | None:
    """The files of an export whose SHA-256 differs from ``FILE.sha256`` ([] when sound; None without the file)."""
    sums = Path(weights).with_suffix(EXPORT_DIGESTS)
    if not sums.is_file():
        return None
    problems = []
    for line in sums.read_text().splitlines():
        digest, _, name = line.partition("  ")
        file = sums.parent / name
        if not name or len(digest) != 64:
            problems.append(f"{sums}: unreadable line {line!r}")
        elif not file.is_file():
            problems.append(f"{file}: missing")
        elif sha256_digest(file) != digest:
            problems.append(f"{file}: its content differs from the SHA-256 in {sums.name} (damaged since the export)")
    return problems


def refuse_damaged_export(weights: Path) -> None:
    """ValueError naming the damaged files of an export; a warning when it carries no digests."""
    problems = export_problems(weights)
    if problems is None:
        log.warning("%s has no %s beside it (exported before digests were written): it is not checked", weights,
                    Path(weights).with_suffix(EXPORT_DIGESTS).name)
    elif problems:
        raise ValueError(f"export {weights} is damaged: " + "; ".join(problems))
