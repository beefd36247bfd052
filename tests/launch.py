"""Multi-process test runs: the real entry point (launch/stage1.py, launch/stage2.py) on gloo ranks.

Every distributed test goes through here, so the tests exercise the same code path as a GPU run: separate
processes, a real process group (env:// rendezvous), FSDP2 and DCP. By default the ranks are started as torchrun
starts them (RANK, LOCAL_RANK, WORLD_SIZE, LOCAL_WORLD_SIZE, MASTER_ADDR, MASTER_PORT) by :func:`spawn_ranks`,
each a fork of an interpreter that has already imported what every rank imports (:data:`PRELOAD`: torch, DCP,
DTensor, FSDP2, the trainer), which then runs the script as ``__main__`` in a session of its own with the launch's
environment and its own stdout and stderr. Those imports are about 4 s of CPU per rank, most of a toy launch's
CPU (docs/tests.md); a fork skips them, and the rank then runs the same code. ``fresh=True`` starts each rank as a
new interpreter instead (``python SCRIPT ...``), and so does a launch whose environment changes a variable that
torch reads when it is imported (:data:`IMPORT_ENV`). torchrun and accelerate launch themselves still start the
runs whose claim is about them (``launcher=``: restarts, the accelerate path, tests/test_spmd.py,
tests/test_training.py's launcher checks).
"""

from __future__ import annotations

import atexit
import io
import json
import multiprocessing
import os
import runpy
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from awam_dist.distributed.checkpoint import consolidated_model_state

REPO = Path(__file__).resolve().parents[1]
STAGE1 = REPO / "launch" / "stage1.py"
STAGE2 = REPO / "launch" / "stage2.py"
TOY = REPO / "tests" / "configs" / "plain_toy.yaml"  # the toy model without a curriculum
STAGE1_TOY = REPO / "configs" / "stage1_toy.yaml"  # the user-facing toy run (data/toy, every phase)
# Steps that all tests share: short, deterministic, fp32 compute so that parity is tight.
FAST = ("train.micro_batch_size=1", "optim.warmup_steps=0", "dist.param_dtype=fp32")


TORCHRUN = (sys.executable, "-m", "torch.distributed.run", "--standalone")

# What every rank imports before its first step, loaded once by the interpreter that the ranks are forked from.
PRELOAD = ("torch", "torch.distributed.checkpoint", "torch.distributed.fsdp", "awam_dist.train.entry",
           "awam_dist.train.trainer", "tests.launch")
# one thread per rank, and inductor compiles in the rank's own process: its default pool of compile worker
# processes (one per core) costs each compiling rank their start-ups, 27 s of CPU in the compiled 2-rank test.
# Read when torch is imported, so the preloaded interpreter is started with them and a launch that sets them
# otherwise gets fresh interpreters.
IMPORT_ENV = {"OMP_NUM_THREADS": "1", "TORCHINDUCTOR_COMPILE_THREADS": "1"}


def launch(nproc: int, run_dir: Path, *overrides: str, config: Path | tuple[Path, ...] = TOY, env: dict | None = None,
           launcher: tuple[str, ...] | None = None, timeout: float | None = None, check: bool = True,
           script: Path = STAGE1, fresh: bool = False) -> subprocess.CompletedProcess:
    """Run launch/stage1.py (or ``script``) on ``nproc`` CPU ranks: started by :func:`spawn_ranks` (forks of the
    preloaded interpreter, or new interpreters with ``fresh``), or by ``launcher`` (a command that takes the script,
    e.g. ``TORCHRUN`` + ``--nproc_per_node=N``)."""
    # Synthetic data unless a test asks for shards: its samples are a function of the global sample
    # index, so runs at different world sizes see the same data and can be compared parameter by parameter.
    # No W&B unless a test asks for it (it starts a service process per run).
    configs = [a for c in (config if isinstance(config, tuple) else (config,)) for a in ("--config", str(c))]
    args = [str(script), *configs, f"run.dir={run_dir}", "dist.device=cpu", "data.source=synthetic",
            "log.wandb=disabled", *overrides]
    full_env = {**os.environ, **IMPORT_ENV, **(env or {})}
    timeout = timeout or 200 + 100 * nproc  # ranks share 2 cores in CI
    if launcher is None:
        proc = spawn_ranks(nproc, args, full_env, timeout, fresh=fresh)
    else:
        proc = run_launcher([*launcher, *args], full_env, timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(proc.args)} failed with {proc.returncode}:\n{proc.stdout[-4000:]}\n"
                             f"{proc.stderr[-8000:]}")
    return proc


def run_launcher(cmd: list[str], env: dict, timeout: float) -> subprocess.CompletedProcess:
    """A launcher command (torchrun, accelerate launch) to its end, its output captured."""
    with subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                          text=True) as child:
        try:
            stdout, stderr = child.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            # SIGTERM, which the launcher passes on to its ranks (each in a session of its own, so a SIGKILL of
            # the launcher alone would leave them running, holding the cores for the rest of the suite).
            child.send_signal(signal.SIGTERM)
            try:
                stdout, stderr = child.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                child.kill()
                stdout, stderr = child.communicate()
            raise AssertionError(f"{' '.join(cmd)} timed out after {timeout} s:\n{stdout[-4000:]}\n{stderr[-8000:]}")
    return subprocess.CompletedProcess(cmd, child.returncode, stdout, stderr)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ForkedRank:
    """A rank forked from the preloaded interpreter, with the part of :class:`subprocess.Popen` that
    :func:`spawn_ranks` uses."""

    def __init__(self, args: list[str], env: dict, out: Path, err: Path):
        self.process = preloaded().Process(target=run_forked, args=(args, env, str(out), str(err)), daemon=False)
        self.process.start()

    def poll(self) -> int | None:
        return self.process.exitcode

    returncode = property(poll)

    def terminate(self) -> None:
        self.process.terminate()

    def kill(self) -> None:
        self.process.kill()

    def wait(self, timeout: float | None = None) -> int:
        self.process.join(timeout)
        if self.process.exitcode is None:
            raise subprocess.TimeoutExpired("forked rank", timeout)
        return self.process.exitcode


def preloaded() -> multiprocessing.context.ForkServerContext:
    """The forkserver context whose server (one per test process, started at its first rank) has imported PRELOAD
    with IMPORT_ENV set."""
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(list(PRELOAD))
    from multiprocessing import forkserver

    saved = {k: os.environ.get(k) for k in IMPORT_ENV}
    os.environ.update(IMPORT_ENV)
    try:
        forkserver.ensure_running()
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k)
            else:
                os.environ[k] = v
    return context


def run_forked(args: list[str], env: dict, out: str, err: str) -> None:
    """In the forked rank: what ``subprocess.Popen([python, *args], env=env, stdout=out, stderr=err, cwd=REPO,
    start_new_session=True)`` gives a new interpreter, then the script as ``__main__`` and the interpreter's exit
    handlers. The exit status is the script's (a SystemExit's code, 1 for an exception, os._exit's)."""
    from multiprocessing import resource_tracker

    os.setsid()
    os.chdir(REPO)
    resource_tracker._resource_tracker = resource_tracker.ResourceTracker()  # its own, as a new interpreter has
    os.environ.clear()
    os.environ.update(env)
    for fd, path in ((1, out), (2, err)):
        target = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(target, fd)
        os.close(target)
    sys.stdout = io.TextIOWrapper(io.FileIO(1, "w", closefd=False))
    sys.stderr = io.TextIOWrapper(io.FileIO(2, "w", closefd=False), line_buffering=True)
    script = str(Path(args[0]).resolve())
    sys.argv = list(args)
    sys.path[0] = os.path.dirname(script)  # as for ``python SCRIPT``
    try:
        runpy.run_path(script, run_name="__main__")
    finally:
        atexit._run_exitfuncs()
        sys.stdout.flush()
        sys.stderr.flush()


def spawn_ranks(nproc: int, args: list[str], env: dict, timeout: float,
                fresh: bool = False) -> subprocess.CompletedProcess:
    """``python ARGS`` on ``nproc`` ranks with the environment torchrun gives them, as torchrun runs them: when a
    rank fails the others are stopped (SIGTERM, then SIGKILL), and the result is the first failure's exit status
    (0 when all succeed) with every rank's stdout and stderr, rank by rank. Each rank is a fork of the preloaded
    interpreter (:class:`ForkedRank`), or with ``fresh`` (or an ``env`` that sets IMPORT_ENV's variables otherwise)
    a new interpreter."""
    fresh = fresh or any(env.get(k) != v for k, v in IMPORT_ENV.items())  # the fork's torch was imported with them
    port, ranks, outputs = free_port(), [], []
    logs = Path(tempfile.mkdtemp(prefix="ranks-"))
    for rank in range(nproc):
        out, err = logs / f"{rank}.out", logs / f"{rank}.err"
        rank_env = {**env, "RANK": str(rank), "LOCAL_RANK": str(rank), "WORLD_SIZE": str(nproc),
                    "LOCAL_WORLD_SIZE": str(nproc), "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)}
        if fresh:
            with open(out, "w") as o, open(err, "w") as e:
                ranks.append(subprocess.Popen([sys.executable, *args], cwd=REPO, env=rank_env, stdout=o, stderr=e,
                                              start_new_session=True))
        else:
            ranks.append(ForkedRank(args, rank_env, out, err))
        outputs.append((out, err))
    deadline, failed, timed_out = time.monotonic() + timeout, None, False
    try:
        while [p.poll() for p in ranks].count(None):  # every rank polled: a failure of any one is seen
            failed = next((p.returncode for p in ranks if p.returncode not in (None, 0)), None)
            if failed is not None or time.monotonic() > deadline:
                timed_out = failed is None
                break
            time.sleep(0.05)
    finally:
        for p in ranks:
            if p.poll() is None:
                p.terminate()
        for p in ranks:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    if failed is None:
        failed = next((p.returncode for p in ranks if p.returncode != 0), 0)
    # a fork that failed before it opened its files (the forkserver's own error is on this process's stderr)
    texts = [tuple(f.read_text() if f.exists() else "" for f in pair) for pair in outputs]
    shutil.rmtree(logs, ignore_errors=True)
    stdout, stderr = "".join(o for o, _ in texts), "".join(e for _, e in texts)
    cmd = [f"spawn_ranks({nproc}{', fresh' if fresh else ''})", sys.executable, *args]
    if timed_out:
        raise AssertionError(f"{' '.join(cmd)} timed out after {timeout} s:\n{stdout[-4000:]}\n{stderr[-8000:]}")
    return subprocess.CompletedProcess(cmd, failed, stdout, stderr)


def metrics(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]


# metrics.jsonl fields that measure the machine (time, memory), not the computation: they differ between runs.
MEASURED = ("samples_per_s", "tokens_per_s", "mfu", "mem_peak_bytes", "data_wait_frac", "predicted_world_s",
            "val/seconds", "val/time_frac")


def computed(rows: list[dict]) -> list[dict]:
    """The rows without their MEASURED fields, for comparing two runs."""
    return [{k: v for k, v in row.items() if k not in MEASURED} for row in rows]


def final_params(run_dir: Path) -> dict:
    """The model parameters of the run's newest checkpoint."""
    latest = run_dir / "checkpoints" / (run_dir / "checkpoints" / "latest").read_text().strip()
    if (latest / "deepspeed").is_dir():
        from awam_dist.distributed.deepspeed import consolidated_model_state_deepspeed

        return consolidated_model_state_deepspeed(latest)
    return consolidated_model_state(latest)


def max_difference(a: dict, b: dict) -> float:
    assert a.keys() == b.keys()
    return max(float((a[k].double() - b[k].double()).abs().max()) for k in a)


def assert_same_run(a: Path, b: Path) -> None:
    """Two runs that computed the same thing: equal metrics rows (but the MEASURED fields) and final parameters."""
    assert computed(metrics(a)) == computed(metrics(b))
    assert max_difference(final_params(a), final_params(b)) == 0.0


def straight_and_resumed(root: Path, *overrides: str, stop_at: int, nproc: int = 2) -> tuple[Path, Path]:
    """The run straight, and the same run stopped at ``stop_at`` and resumed; asserts they are the same run."""
    straight, resumed = root / "straight", root / "resumed"
    launch(nproc, straight, *overrides)
    launch(nproc, resumed, *overrides, f"train.stop_at={stop_at}")
    launch(nproc, resumed, *overrides)
    assert_same_run(resumed, straight)
    return straight, resumed
