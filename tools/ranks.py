"""Benchmarks on real gloo ranks: a tool re-launches itself in ``--worker`` mode under torchrun and reads rank 0's JSON.

Used by tools/memory_plan.py, tools/bench_train.py, tools/bench_startup.py and tools/bench_loader.py.
:func:`launch_workers` starts the ranks (``python -m torch.distributed.run --standalone``) and
returns what rank 0 wrote to ``--out``; :func:`worker_main` is a worker's body: process group
from the config, the work, rank 0's result to ``--out``, and the exit through
``awam_dist.distributed.env.finish`` (docs/design.md#the-gloo-exit-crash).
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import tarfile
import tempfile
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

REPO = Path(__file__).resolve().parents[1]


def launch_workers(script: str | Path, ranks: int, worker_args: list[str], threads: int = 1,
                   timeout: float = 3600, code: Path | None = None) -> dict:
    """Run ``script --worker --out FILE *worker_args`` on ``ranks`` CPU ranks; rank 0's JSON result.

    ``code``: a directory whose awam_dist the workers import instead of this checkout's (see :func:`export_revision`).
    """
    with tempfile.TemporaryDirectory(prefix=f"{Path(script).stem}-") as tmp:
        out = Path(tmp) / "rank0.json"
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={ranks}",
               str(Path(script).resolve()), "--worker", "--out", str(out), *worker_args]
        env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
        if code is not None:
            env["PYTHONPATH"] = os.pathsep.join([str(code), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)
        if proc.returncode != 0 or not out.exists():
            raise RuntimeError(f"{' '.join(cmd)} failed with status {proc.returncode}:\n"
                               f"{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}")
        return json.loads(out.read_text())


def export_revision(revision: str, into: Path) -> Path:
    """The awam_dist package and configs of git ``revision`` under ``into`` (git archive, no checkout), for a
    benchmark's 'before' run in the same invocation."""
    archive = subprocess.run(["git", "archive", "--format=tar", revision, "awam_dist", "configs"], cwd=REPO,
                             check=True, capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        tar.extractall(into, filter="data")
    return into


def worker_main(dist_config, work: Callable, out: str | Path) -> NoReturn:
    """Set up the process group from ``dist_config``, run ``work(env)``, write rank 0's result to ``out``, exit."""
    from awam_dist.distributed import env as dist_env

    env = dist_env.setup(dist_config)
    status = 0
    try:
        result = work(env)
        if env.is_main:
            Path(out).write_text(json.dumps(result))
    except Exception:
        traceback.print_exc()
        status = 1
    dist_env.finish(status)
