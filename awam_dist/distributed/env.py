"""Process group and device mesh from the launcher's environment (accelerate launch / torchrun).

``setup`` reads RANK, WORLD_SIZE, LOCAL_RANK, LOCAL_WORLD_SIZE and MASTER_ADDR/PORT, picks
nccl with one GPU per rank or gloo on CPU, and builds the FSDP mesh: 1-D ('shard',) or, for
HSDP, 2-D ('replicate', 'shard') with shard groups of ``dist.shard_size`` ranks (default: the
ranks of one node). Without a launcher it runs as a single process (world size 1) on an
in-memory store, so the same code path serves a laptop, a CPU test and 64 GPUs.

``finish`` is how every rank must end: on gloo a rank that used FSDP2 can abort at interpreter
exit (docs/design.md#the-gloo-exit-crash), so it destroys the process group, flushes and leaves with os._exit.
"""

from __future__ import annotations

import datetime
import logging
import os
import sys
from dataclasses import dataclass
from typing import NoReturn

import torch
import torch.distributed as dist
from torch.distributed.device_mesh import DeviceMesh, init_device_mesh

from awam_dist.config import ConfigError, DistConfig

log = logging.getLogger(__name__)


@dataclass
class DistEnv:
    rank: int
    world_size: int
    local_rank: int
    local_world_size: int
    device: torch.device
    backend: str  # nccl | gloo
    mesh: DeviceMesh  # ('shard',) or ('replicate', 'shard')

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def shard_mesh(self) -> DeviceMesh:
        return self.mesh["shard"]


def _int_env(name: str, default: int) -> int:
    value = os.environ.get(name)
    return default if value in (None, "") else int(value)


def pick_device(choice: str, local_rank: int) -> torch.device:
    if choice == "cuda" or (choice == "auto" and torch.cuda.is_available()):
        if not torch.cuda.is_available():
            raise ConfigError("dist.device=cuda but no CUDA device is visible")
        if local_rank >= torch.cuda.device_count():
            raise ConfigError(f"LOCAL_RANK {local_rank} but this process sees {torch.cuda.device_count()} GPU(s): "
                              "start one rank per visible GPU (or let every rank see all GPUs of its node)")
        return torch.device("cuda", local_rank)
    return torch.device("cpu")


def mesh_shape(kind: str, world_size: int, shard_size: int) -> tuple[tuple[int, ...], tuple[str, ...]]:
    """The mesh of ``dist.mesh``: ((world,), ('shard',)) or ((replicas, shard), ('replicate', 'shard'))."""
    if kind == "fsdp":
        return (world_size,), ("shard",)
    if shard_size < 1 or world_size % shard_size:
        raise ConfigError(f"dist.mesh=hsdp needs dist.shard_size ({shard_size}) to divide the world size ({world_size})")
    return (world_size // shard_size, shard_size), ("replicate", "shard")


def restart_safe_store(world_size: int, rank: int, timeout: datetime.timedelta) -> dist.Store | None:
    """The launcher's store with a prefix per restart attempt, for single-node torchelastic launches.

    After ``--max_restarts`` restarts the workers, torchelastic's store still holds the previous
    attempt's keys, and gloo (or nccl) can read a dead rank's address from them and fail or hang
    (pytorch#135712). One agent numbers its attempts consistently, so on one node the attempt
    number isolates the keys. With several nodes each agent counts its own restarts; there the
    default initialisation is used and TORCH_DISABLE_SHARE_RDZV_TCP_STORE=1 is the documented remedy.
    """
    attempt = os.environ.get("TORCHELASTIC_RESTART_COUNT")
    if attempt is None:
        return None
    agent_store = os.environ.get("TORCHELASTIC_USE_AGENT_STORE") == "True"
    if _int_env("GROUP_WORLD_SIZE", 1) != 1:
        if agent_store and _int_env("TORCHELASTIC_MAX_RESTARTS", 0) > 0 and rank == 0:
            log.warning("restarts on several nodes with torchelastic's shared store can read a failed attempt's "
                        "addresses and hang (pytorch#135712): set TORCH_DISABLE_SHARE_RDZV_TCP_STORE=1 for the "
                        "launcher, as launch/slurm/stage1.sbatch does")
        return None
    store = dist.TCPStore(os.environ["MASTER_ADDR"], int(os.environ["MASTER_PORT"]), world_size,
                          is_master=not agent_store and rank == 0, timeout=timeout, multi_tenant=not agent_store)
    return dist.PrefixStore(f"awam/attempt_{attempt}", store)


def setup(cfg: DistConfig) -> DistEnv:
    """Initialise (or join) the default process group and build the mesh."""
    launched = "RANK" in os.environ and "WORLD_SIZE" in os.environ
    rank = _int_env("RANK", 0)
    world_size = _int_env("WORLD_SIZE", 1)
    local_rank = _int_env("LOCAL_RANK", 0)
    local_world_size = _int_env("LOCAL_WORLD_SIZE", world_size)
    device = pick_device(cfg.device, local_rank)
    backend = "nccl" if device.type == "cuda" else "gloo"
    shape, names = mesh_shape(cfg.mesh, world_size, cfg.shard_size or local_world_size)  # checked before joining
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        timeout = datetime.timedelta(seconds=cfg.timeout_s)
        device_id = device if device.type == "cuda" else None
        store = restart_safe_store(world_size, rank, timeout) if launched else None
        if store is not None:
            dist.init_process_group(backend, store=store, rank=rank, world_size=world_size, timeout=timeout,
                                    device_id=device_id)
        elif launched:
            dist.init_process_group(backend, timeout=timeout, device_id=device_id)
        else:  # a plain `python launch/stage1.py`: one rank, nothing to rendezvous with
            dist.init_process_group(backend, store=dist.HashStore(), rank=0, world_size=1, timeout=timeout)
    mesh = init_device_mesh(device.type, shape, mesh_dim_names=names)
    env = DistEnv(rank, world_size, local_rank, local_world_size, device, backend, mesh)
    if env.is_main:
        log.info("%d rank(s), %s on %s, mesh %s %s", world_size, backend, device.type, names, shape)
    return env


def finish(status: int = 0) -> NoReturn:
    """End this rank: destroy the process group, flush, and exit without interpreter teardown."""
    try:
        if dist.is_initialized():
            dist.destroy_process_group()
    finally:
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
