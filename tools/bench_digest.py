"""What content digests cost: hash throughput per library, a save with and without hashing, verification against
a resume's load, and what that means for the paper's Stage I checkpoint at 64 ranks.

    python tools/bench_digest.py [--gib 1] [--tensors 256] [--repeats 7] [--out runs/bench-digest]

In one process on this machine, all in the same invocation so that the ratios compare like with like:

1. Hashing 256 MiB in memory with XXH3-128, XXH3-64, CRC32C (if google-crc32c is installed), BLAKE2b and
   SHA-256: GiB/s, and each as a ratio to XXH3-128 (the checkpoints' digest).
2. A DCP save of ``--gib`` GiB of fp32 tensors with DCP's FileSystemWriter against the project's
   DigestingWriter (hashes as it writes): the hashing's share of a save.
3. A DCP load of that checkpoint into preallocated tensors (what a resume does), verifying it alone
   (``content_problems``: read every file back and hash it), and the checkpointer's load, which verifies in a
   background thread while DCP reads (what a resume runs): all from the page cache, interleaved (the two
   loads in alternating order), the median of ``--repeats``.
4. The paper's Stage I checkpoint (27.23 GiB: every parameter fp32 plus AdamW, tools/memory_plan.py) split over
   64 ranks, each verifying the files it wrote: seconds per rank at the measured rate.

Writes ``OUT/bench_digest.json`` and ``OUT/bench_digest.png``; prints a table.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import statistics
import tempfile
import time
import warnings
from pathlib import Path

import torch
import torch.distributed.checkpoint as dcp
import xxhash

from awam_dist.config import CheckpointConfig
from awam_dist.distributed.checkpoint import Checkpointer
from awam_dist.distributed.verify import content_problems, write_complete
from awam_dist.distributed.digests import ALGORITHM, DigestingWriter

PAPER_STAGE1_GIB, PAPER_RANKS = 27.23, 64


def hash_rates(size: int = 1 << 28) -> dict[str, float]:
    """GiB/s of each hash over ``size`` random bytes in memory (the best of 3)."""
    data = os.urandom(size)
    hashes = {"xxh3_128": lambda b: xxhash.xxh3_128(b).digest(), "xxh3_64": lambda b: xxhash.xxh3_64(b).digest(),
              "blake2b": lambda b: hashlib.blake2b(b).digest(), "sha256": lambda b: hashlib.sha256(b).digest()}
    try:
        import google_crc32c

        hashes["crc32c"] = google_crc32c.value
    except ImportError:
        pass
    rates = {}
    for name, run in hashes.items():
        best = min(_seconds(lambda: run(data)) for _ in range(3))
        rates[name] = size / 2**30 / best
    return rates


def _seconds(work) -> float:
    start = time.perf_counter()
    work()
    return time.perf_counter() - start


def state_of(gib: float, tensors: int) -> dict[str, torch.Tensor]:
    numel = int(gib * 2**30 / 4 / tensors)
    generator = torch.Generator().manual_seed(0)
    return {f"t{i:04d}": torch.randn(numel, generator=generator) for i in range(tensors)}


def save(state, path: Path, digesting: bool) -> float:
    shutil.rmtree(path, ignore_errors=True)
    writer = DigestingWriter(path, rank=0) if digesting else dcp.FileSystemWriter(path)
    seconds = _seconds(lambda: dcp.save(state, storage_writer=writer, no_dist=True))
    if digesting:  # what the checkpointer does when it publishes
        write_complete(path, 0, 1)
    return seconds


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--gib", type=float, default=1.0, help="checkpoint size (default 1 GiB)")
    parser.add_argument("--tensors", type=int, default=256, help="tensors it is split into (default 256)")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--out", type=Path, default=Path("runs/bench-digest"))
    parser.add_argument("--scratch", type=Path, default=None, help="where the checkpoint is written (default: tmp)")
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore", message="torch.distributed is disabled")
    torch.set_num_threads(1)  # one rank's thread, as under the launcher (OMP_NUM_THREADS=1)

    rates = hash_rates()
    state = state_of(args.gib, args.tensors)
    size = sum(t.numel() * 4 for t in state.values()) / 2**30
    scratch = Path(tempfile.mkdtemp(dir=args.scratch))
    plain, digested = scratch / "plain", scratch / "digested"
    save_plain = statistics.median(save(state, plain, False) for _ in range(args.repeats))
    save_digest = statistics.median(save(state, digested, True) for _ in range(args.repeats))
    target = {k: torch.empty_like(v) for k, v in state.items()}
    checkpointer = Checkpointer(scratch, CheckpointConfig(), rank=0, world_size=1)
    loads, verifies, verified_loads = [], [], []
    plain_load = lambda: dcp.load(target, checkpoint_id=str(digested), no_dist=True)  # noqa: E731
    for i in range(args.repeats):  # interleaved, the pair's order alternating, so that neither goes first always
        verifies.append(_seconds(lambda: content_problems(digested)))
        for which in ((0, 1) if i % 2 == 0 else (1, 0)):
            if which == 0:
                loads.append(_seconds(plain_load))
            else:
                verified_loads.append(_seconds(lambda: checkpointer.load(digested, target)))
    assert content_problems(digested) == [] and all(torch.equal(target[k], state[k]) for k in state)
    shutil.rmtree(scratch)
    load, verify, verified_load = (statistics.median(x) for x in (loads, verifies, verified_loads))
    verify_rate = size / verify
    per_rank_gib = PAPER_STAGE1_GIB / PAPER_RANKS
    report = {
        "hash_gib_per_s": rates, "checkpoint_gib": size, "tensors": args.tensors,
        "save_s": {"plain": save_plain, "digesting": save_digest},
        "save_overhead": save_digest / save_plain - 1,
        "load_s": load, "verify_s": verify, "verify_gib_per_s": verify_rate, "verify_over_load": verify / load,
        "verified_load_s": verified_load, "verified_load_overhead": verified_load / load - 1,
        "paper_stage1": {"checkpoint_gib": PAPER_STAGE1_GIB, "ranks": PAPER_RANKS, "per_rank_gib": per_rank_gib,
                         "verify_s_per_rank": per_rank_gib / verify_rate,
                         "hash_s_per_rank_at_save": per_rank_gib / rates[ALGORITHM]},
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_digest.json").write_text(json.dumps(report, indent=1))
    print(table(report))
    plot(report, args.out / "bench_digest.png")
    return report


def table(r: dict) -> str:
    base = r["hash_gib_per_s"][ALGORITHM]
    lines = ["| hash (in memory) | GiB/s | x XXH3-128 |", "|---|---|---|"]
    lines += [f"| {name} | {rate:.2f} | {rate / base:.2f} |" for name, rate in
              sorted(r["hash_gib_per_s"].items(), key=lambda kv: -kv[1])]
    p = r["paper_stage1"]
    lines += ["", f"checkpoint {r['checkpoint_gib']:.2f} GiB in {r['tensors']} tensors, one process, page cache:",
              f"- save: {r['save_s']['plain']:.2f} s plain, {r['save_s']['digesting']:.2f} s hashing as it writes "
              f"({100 * r['save_overhead']:+.1f}%)",
              f"- resume: DCP load {r['load_s']:.3f} s; verifying alone {r['verify_s']:.3f} s "
              f"({r['verify_gib_per_s']:.2f} GiB/s, {100 * r['verify_over_load']:.1f}% of the load, if done first)",
              f"- the checkpointer's load, verifying beside it: {r['verified_load_s']:.3f} s "
              f"({100 * r['verified_load_overhead']:+.1f}% on the load)",
              f"- paper Stage I at {p['ranks']} ranks: {p['per_rank_gib']:.3f} GiB per rank, verified in "
              f"{p['verify_s_per_rank']:.2f} s (hashed at save in {p['hash_s_per_rank_at_save']:.3f} s)"]
    return "\n".join(lines)


def plot(r: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.6))
    names = sorted(r["hash_gib_per_s"], key=lambda n: -r["hash_gib_per_s"][n])
    left.barh(names, [r["hash_gib_per_s"][n] for n in names], color=["C0" if n == ALGORITHM else "C7" for n in names])
    left.invert_yaxis()
    left.set_xlabel("GiB/s, one core, in memory")
    left.set_title("hash throughput")
    bars = {"save": r["save_s"]["plain"], "save\n+ hash": r["save_s"]["digesting"], "load": r["load_s"],
            "verify\nalone": r["verify_s"], "load +\nverify beside": r["verified_load_s"]}
    right.bar(list(bars), list(bars.values()), color=["C7", "C0", "C7", "C1", "C0"])
    right.set_ylabel("seconds")
    right.set_title(f"{r['checkpoint_gib']:.2f} GiB checkpoint, page cache")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
