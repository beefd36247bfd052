"""The policy benchmark's processes: builders, trainings and evaluations as a graph of jobs, each a command with its
environment and log, run at most N at a time in dependency order."""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

# the checkout the benchmark runs in: its configs/, launch/ and tools/
REPO = Path(__file__).resolve().parents[2]


def child_env(threads: int) -> dict:
    """The environment of a worker process limited to ``threads`` threads (OpenMP, MKL, OpenBLAS, torch)."""
    n = str(max(1, threads))
    return {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "osmesa"), "OMP_NUM_THREADS": n,
            "MKL_NUM_THREADS": n, "OPENBLAS_NUM_THREADS": n, "PYTHONPATH": str(REPO)}


def run_graph(jobs: dict, after: dict | None = None, slots: int | None = None, progress=None,
              poll: float = 0.2, refresh: float = 2.0) -> None:
    """Run the named jobs ``{name: (cmd, env, log)}``, at most ``slots`` at a time (default: all), each once every job
    it comes ``after`` (``{name: [names]}``) has succeeded; of the jobs ready when a slot frees, the first in
    ``jobs``' order starts (the order is the priority). Jobs are checked every ``poll`` seconds (a finished one's
    successors start at once), ``progress()`` is called every ``refresh`` seconds (it may read files); output goes to
    each job's log. The first failure stops everything and raises with the end of its log."""
    after = {name: list((after or {}).get(name, ())) for name in jobs}
    unknown = {d for deps in after.values() for d in deps} - set(jobs)
    if unknown:
        raise ValueError(f"jobs wait for unknown jobs {sorted(unknown)}")
    slots = max(1, slots or len(jobs))
    waiting, done, running = list(jobs), set(), {}  # running: name -> Popen

    def start_ready() -> None:
        for name in [n for n in waiting if set(after[n]) <= done]:
            if len(running) >= slots:
                return
            cmd, env, log = jobs[name]
            log.parent.mkdir(parents=True, exist_ok=True)
            running[name] = subprocess.Popen(cmd, env=env, cwd=REPO, stdout=log.open("a"), stderr=subprocess.STDOUT)
            waiting.remove(name)

    shown = float("-inf")
    try:
        start_ready()
        while running:
            for name, proc in list(running.items()):
                if proc.poll() is None:
                    continue
                cmd, _, log = jobs[name]
                if proc.returncode:
                    tail = log.read_text(errors="replace")[-3000:]
                    raise SystemExit(f"failed ({proc.returncode}): {' '.join(map(str, cmd))}\n--- {log} (end) ---\n"
                                     f"{tail}")
                del running[name]
                done.add(name)
            start_ready()
            if progress and (time.monotonic() - shown >= refresh or not running):
                progress()
                shown = time.monotonic()
            if running:
                time.sleep(poll)
        if waiting:  # a cycle: nothing runs and something waits
            raise ValueError(f"jobs {waiting} wait for each other")
    finally:
        for proc in running.values():
            if proc.poll() is None:
                proc.terminate()


def run_all(jobs: list, progress=None, poll: float = 0.2) -> None:
    """Run the jobs at once: a job is ``(cmd, env, log)`` or a chain of them (a list), whose commands run one after
    another (the next when the previous succeeded). :func:`run_graph` with one slot per chain."""
    chains = [list(job) if isinstance(job, list) else [job] for job in jobs]
    named = {(i, k): job for i, chain in enumerate(chains) for k, job in enumerate(chain)}
    run_graph(named, {(i, k): [(i, k - 1)] for (i, k) in named if k}, len(chains), progress, poll)
