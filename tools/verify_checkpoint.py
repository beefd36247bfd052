"""Verify training checkpoints, exports and policy bundles by content, offline: one line per bad file.

    awam-verify-checkpoint runs/X                                  # every checkpoint of a run (and checkpoints/bad/)
    awam-verify-checkpoint runs/X/checkpoints/step_00001000        # one checkpoint
    awam-verify-checkpoint model.safetensors                       # an export, against model.sha256
    awam-verify-checkpoint bundles/X                               # a policy bundle, against bundle.json

A checkpoint's files are checked against the XXH3-128 digests its ranks wrote into complete.json
while saving; an export's and a bundle's against their SHA-256. Each bad file is printed as
``BAD <file>: <reason>`` on stdout; a summary goes to stderr. Exit status 0 when everything that
was checked is sound, 1 when something is damaged, 2 when PATH is none of these. A checkpoint
written before digests were recorded is reported as ``UNVERIFIED`` (its sizes are checked).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from awam_dist.distributed.checkpoint import BAD
from awam_dist.distributed.verify import COMPLETE, content_problems, export_problems
from awam_dist.infer import bundle as bundles


def _size(paths: list[Path]) -> int:
    return sum(f.stat().st_size for p in paths for f in ([p] if p.is_file() else p.rglob("*")) if f.is_file())


def checkpoints_of(path: Path) -> list[Path]:
    """The checkpoint directories PATH names: itself, or a run's checkpoints (those set aside as bad too)."""
    root = path / "checkpoints"
    if root.is_dir():
        return sorted(p for p in [*root.glob("step_*"), *(root / BAD).glob("step_*")] if p.is_dir())
    return [path]


def check(path: Path) -> tuple[list[str], list[str], list[Path]]:
    """(bad lines, unverified lines, what was read) of PATH; ValueError when it is none of the kinds above."""
    if path.suffix == ".safetensors" and path.is_file():
        problems = export_problems(path)
        if problems is None:
            return [], [f"{path}: no {path.with_suffix('.sha256').name} beside it"], [path]
        return problems, [], [path, path.with_suffix(".yaml")]
    if bundles.is_bundle(path):
        try:
            files = json.loads((path / bundles.MANIFEST).read_text())["files"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            return [f"{path / bundles.MANIFEST}: unreadable ({type(exc).__name__}: {exc})"], [], [path]
        return bundles.file_problems(path, files, hashes=True), [], [path]
    if path.is_dir() and ((path / COMPLETE).is_file() or (path / "checkpoints").is_dir()):
        bad, unverified, checked = [], [], checkpoints_of(path)
        for checkpoint in checked:
            problems = content_problems(checkpoint)
            if problems is None:
                unverified.append(f"{checkpoint}: no content digests in its {COMPLETE} (sizes match)")
            bad += [f"{checkpoint / line}" for line in problems or ()]
        return bad, unverified, checked
    raise ValueError(f"{path} is not a checkpoint, a run directory, an exported .safetensors or a policy bundle")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("paths", nargs="+", type=Path, metavar="PATH")
    args = parser.parse_args(argv)
    status = 0
    for path in args.paths:
        start = time.perf_counter()
        try:
            bad, unverified, checked = check(path)
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            status = max(status, 2)
            continue
        for line in bad:
            print(f"BAD {line}")
        for line in unverified:
            print(f"UNVERIFIED {line}")
        seconds, size = time.perf_counter() - start, _size(checked)
        verdict = f"{len(bad)} bad file(s)" if bad else "sound"
        print(f"{path}: {verdict}; {size / 2**30:.3f} GiB read in {seconds:.2f} s", file=sys.stderr)
        status = max(status, 1 if bad else 0)
    return status


if __name__ == "__main__":
    sys.exit(main())
