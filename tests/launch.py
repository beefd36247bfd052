"""Multi-process test runs: the real entry point (launch/stage1.py, launch/stage2.py) on gloo ranks.

Every distributed test goes through here, so the tests exercise the same code path as a GPU run: separate
processes, a real process group (env:// rendezvous), FSDP2 and DCP. By default the ranks are started as torchrun
starts them (RANK, LOCAL_RANK, WORLD_SIZE, LOCAL_WORLD_SIZE, MASTER_ADDR, MASTER_PORT) by :func:`spawn_ranks`, a
spawner that imports nothing heavy: torchrun's own process imports torch and costs 1.5 s of wall and 1.7 s of CPU
per launch, a sixth of a toy launch and about 100 s of the suite on 2 cores (docs/tests.md). torchrun and
accelerate launch themselves still start the runs whose claim is about them (``launcher=``: restarts, the
accelerate path, the DeepSpeed launches' torchrun, tests/test_spmd.py, tests/test_training.py's launcher checks).
"""

from __future__ import annotations

import json
import os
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


def launch(nproc: int, run_dir: Path, *overrides: str, config: Path | tuple[Path, ...] = TOY, env: dict | None = None,
           launcher: tuple[str, ...] | None = None, timeout: float | None = None, check: bool = True,
           script: Path = STAGE1) -> subprocess.CompletedProcess:
    """Run launch/stage1.py (or ``script``) on ``nproc`` CPU ranks: started by :func:`spawn_ranks`, or by
    ``launcher`` (a command that takes the script, e.g. ``TORCHRUN`` + ``--nproc_per_node=N``)."""
    # Synthetic data unless a test asks for shards: its samples are a function of the global sample
    # index, so runs at different world sizes see the same data and can be compared parameter by parameter.
    # No W&B unless a test asks for it (it starts a service process per run).
    configs = [a for c in (config if isinstance(config, tuple) else (config,)) for a in ("--config", str(c))]
    args = [str(script), *configs, f"run.dir={run_dir}", "dist.device=cpu", "data.source=synthetic",
            "log.wandb=disabled", *overrides]
    # one thread per rank, and inductor compiles in the rank's own process: its default pool of compile worker
    # processes (one per core) costs each compiling rank their start-ups, 27 s of CPU in the compiled 2-rank test
    full_env = {**os.environ, "OMP_NUM_THREADS": "1", "TORCHINDUCTOR_COMPILE_THREADS": "1", **(env or {})}
    timeout = timeout or 200 + 100 * nproc  # ranks share 2 cores in CI
    if launcher is None:
        proc = spawn_ranks(nproc, args, full_env, timeout)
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


def spawn_ranks(nproc: int, args: list[str], env: dict, timeout: float) -> subprocess.CompletedProcess:
    """``python ARGS`` on ``nproc`` ranks with the environment torchrun gives them, as torchrun runs them: when a
    rank fails the others are stopped (SIGTERM, then SIGKILL), and the result is the first failure's exit status
    (0 when all succeed) with every rank's stdout and stderr, rank by rank."""
    port, ranks, outputs = free_port(), [], []
    for rank in range(nproc):
        out, err = tempfile.TemporaryFile("w+"), tempfile.TemporaryFile("w+")
        rank_env = {**env, "RANK": str(rank), "LOCAL_RANK": str(rank), "WORLD_SIZE": str(nproc),
                    "LOCAL_WORLD_SIZE": str(nproc), "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)}
        ranks.append(subprocess.Popen([sys.executable, *args], cwd=REPO, env=rank_env, stdout=out, stderr=err,
                                      start_new_session=True))
        outputs.append((out, err))
    deadline, failed, timed_out = time.monotonic() + timeout, None, False
    try:
        while any(p.poll() is None for p in ranks):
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
    texts = []
    for out, err in outputs:
        out.seek(0), err.seek(0)
        texts.append((out.read(), err.read()))
        out.close(), err.close()
    stdout, stderr = "".join(o for o, _ in texts), "".join(e for _, e in texts)
    cmd = [f"spawn_ranks({nproc})", sys.executable, *args]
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
