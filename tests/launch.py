"""Multi-process test runs: the real entry point under torchrun (or accelerate launch) with gloo ranks.

Every distributed test goes through here, so the tests exercise the same code path as a
GPU run: separate processes, a real process group, FSDP2 and DCP.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

from awam_dist.distributed.checkpoint import consolidated_model_state

REPO = Path(__file__).resolve().parents[1]
STAGE1 = REPO / "launch" / "stage1.py"
STAGE2 = REPO / "launch" / "stage2.py"
TOY = REPO / "tests" / "configs" / "plain_toy.yaml"  # the toy model without a curriculum
STAGE1_TOY = REPO / "configs" / "stage1_toy.yaml"  # the user-facing toy run (data/toy, every phase)
# Steps that all tests share: short, deterministic, fp32 compute so that parity is tight.
FAST = ("train.micro_batch_size=1", "optim.warmup_steps=0", "dist.param_dtype=fp32")


def launch(nproc: int, run_dir: Path, *overrides: str, config: Path | tuple[Path, ...] = TOY, env: dict | None = None,
           launcher: tuple[str, ...] | None = None, timeout: float | None = None, check: bool = True,
           script: Path = STAGE1) -> subprocess.CompletedProcess:
    """Run launch/stage1.py (or ``script``) on ``nproc`` CPU ranks (torchrun --standalone unless ``launcher``)."""
    launcher = launcher or (sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}")
    # Synthetic data unless a test asks for shards: its samples are a function of the global sample
    # index, so runs at different world sizes see the same data and can be compared parameter by parameter.
    # No W&B unless a test asks for it (it starts a service process per run).
    configs = [a for c in (config if isinstance(config, tuple) else (config,)) for a in ("--config", str(c))]
    cmd = [*launcher, str(script), *configs, f"run.dir={run_dir}", "dist.device=cpu", "data.source=synthetic",
           "log.wandb=disabled", *overrides]
    full_env = {**os.environ, "OMP_NUM_THREADS": "1", **(env or {})}
    timeout = timeout or 200 + 100 * nproc  # ranks share 2 cores in CI
    with subprocess.Popen(cmd, cwd=REPO, env=full_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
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
    proc = subprocess.CompletedProcess(cmd, child.returncode, stdout, stderr)
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} failed with {proc.returncode}:\n{proc.stdout[-4000:]}\n"
                             f"{proc.stderr[-8000:]}")
    return proc


def metrics(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]


# metrics.jsonl fields that measure the machine (time, memory), not the computation: they differ between runs.
MEASURED = ("samples_per_s", "tokens_per_s", "mfu", "mem_peak_bytes", "data_wait_frac", "predicted_world_s")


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
