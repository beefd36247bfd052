"""DCP checkpoints: Stateful pieces, atomic saves, keep-last-K, async saves, resume selection.

A checkpoint is ``run.dir/checkpoints/step_<8-digit step>/``: a torch.distributed.checkpoint
directory holding every Stateful object the trainer hands over (model, optimiser, LR
schedule, the trainer's counters, and one ``rank_<r>`` entry per rank with its data-loader
position and RNG states), the run's resolved ``config.yaml``, and ``complete.json`` (step,
world size, and the size and content digest of every file, :mod:`awam_dist.distributed.verify`),
written last. A save goes to ``.tmp-step_<N>``, is renamed into place
once every rank has written, and only then is ``checkpoints/latest`` rewritten (by
os.replace), so an interrupted save never replaces a usable checkpoint. An async save
(``checkpoint.async_save``) first stages the state into CPU memory in a background thread
(on GPU through reused pinned buffers with non-blocking copies, DCP's ``DefaultStager``) and
then writes it in another; the trainer only waits for the staging, and only before the next
optimiser update changes the parameters (:meth:`Checkpointer.wait_staged`). ``run.resume=auto``
takes the highest step whose files all match ``complete.json`` (``latest`` is for people
and tools); a truncated or half-written one is skipped with a warning, and one whose content
differs from its digests is set aside in ``checkpoints/bad/`` for the next newest (checked in
shares by all ranks, the data files while they load: :meth:`Checkpointer.load`). DCP reshards
model and optimiser state to any world size; per-rank entries are loaded only when the world
size is unchanged.

A run that freezes modules it took from ``run.init_from`` (Stage II: the World and the codec)
stores only its trainable parameters and optimiser state, plus ``init.json``: the resolved
init checkpoint or file and its fingerprint (:func:`fingerprint`). Resuming reads the frozen
weights from there and refuses, naming the difference, when the file moved or changed;
:func:`consolidated_model_state` puts the whole model back together the same way.

Checkpoints are trusted artefacts of this project (DCP's metadata is pickled); share
models as exported safetensors (tools/export.py).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import random
import shutil
import warnings
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch
import torch.distributed as dist
import torch.distributed.checkpoint as dcp
from torch.distributed.checkpoint.api import CheckpointException
from torch.distributed.checkpoint.state_dict import (
    StateDictOptions,
    get_model_state_dict,
    get_optimizer_state_dict,
    set_model_state_dict,
    set_optimizer_state_dict,
)
from torch.distributed.checkpoint.staging import DefaultStager, StagingOptions
from torch.distributed.checkpoint.state_dict_saver import AsyncSaveResponse
from torch.distributed.checkpoint.stateful import Stateful

from awam_dist.config import CheckpointConfig
from awam_dist.distributed.digests import DigestingWriter, is_rank_file, recorded_digests, write_rank_digests
from awam_dist.distributed.verify import (DamagedCheckpoint, agreed_problems, completeness_problem,
                                          content_problems, read_meta, refuse_damaged,
                                          refuse_damaged_export, verify_checkpoint, write_complete)
from awam_dist.files import write_text_atomically

log = logging.getLogger(__name__)

LATEST = "latest"
BEST = "best"  # the checkpoint with the best checkpoint.best_metric, as JSON
CONFIG = "config.yaml"
INIT = "init.json"  # where a checkpoint without its frozen modules finds them
BAD = "bad"  # checkpoints/bad/: checkpoints that failed verification, set aside (never deleted)
_OPTIM_OPTIONS = StateDictOptions(flatten_optimizer_state_dict=True)


def step_name(step: int) -> str:
    return f"step_{step:08d}"


def rank_key(rank: int) -> str:
    return f"rank_{rank:05d}"


class ModelState(Stateful):
    """The model's parameters under their module names (sharded DTensors under FSDP2); with ``trainable_only``
    the frozen ones are left out (they come from the run's init, see the module docstring)."""

    def __init__(self, model: torch.nn.Module, trainable_only: bool = False):
        self.model, self.trainable_only = model, trainable_only

    def state_dict(self):
        state = get_model_state_dict(self.model)
        if self.trainable_only:
            trainable = {name for name, p in self.model.named_parameters() if p.requires_grad}
            state = {name: value for name, value in state.items() if name in trainable}
        return state

    def load_state_dict(self, state_dict) -> None:
        set_model_state_dict(self.model, state_dict, options=StateDictOptions(strict=not self.trainable_only))


class OptimizerState(Stateful):
    """AdamW moments and step counts keyed by parameter name, so they reshard like the model.

    Checkpoints written before every parameter had optimiser state (by this project before it
    created the state eagerly, distributed/optim.py) lack the whole entry of each parameter that
    had not trained yet: :meth:`expect` names what a checkpoint holds, and such a parameter keeps
    its fresh state (step 0, zero moments), which is what it had.
    """

    def __init__(self, model: torch.nn.Module, optimizer: torch.optim.Optimizer):
        self.model, self.optimizer = model, optimizer
        self.absent: dict = {}  # the fresh state of untrained parameters that the checkpoint to load lacks

    def state_dict(self):
        state = get_optimizer_state_dict(self.model, self.optimizer, options=_OPTIM_OPTIONS)
        return {k: v for k, v in state.items() if k not in self.absent}

    def load_state_dict(self, state_dict) -> None:
        state_dict, self.absent = {**self.absent, **state_dict}, {}
        set_optimizer_state_dict(self.model, self.optimizer, state_dict, options=_OPTIM_OPTIONS)

    def expect(self, stored: set[str], prefix: str) -> None:
        """Accept a checkpoint (keys ``stored``, this state under ``prefix``) that lacks whole parameters' state."""
        ours = get_optimizer_state_dict(self.model, self.optimizer, options=_OPTIM_OPTIONS)
        missing = {k for k in ours if prefix + k not in stored}
        params = {k.removeprefix("state.").rsplit(".", 1)[0] for k in missing if k.startswith("state.")}
        partial = [k for k in missing if not k.startswith("state.")]
        partial += [p for p in params if any(prefix + k in stored for k in ours if k.startswith(f"state.{p}."))]
        if partial:
            raise RuntimeError(f"the checkpoint lacks optimiser entries {sorted(partial)[:5]}: it is not a checkpoint "
                               f"of this model and optimiser")
        if params:
            log.warning("the checkpoint has no optimiser state for %d parameters that had not trained yet (a "
                        "checkpoint from before eager optimiser state); they start with fresh state", len(params))
        self.absent = {k: ours[k] for k in missing}


class ObjectState(Stateful):
    """A small object's state through a getter and a setter (trainer counters, data position, RNG)."""

    def __init__(self, get: Callable[[], dict], set_: Callable[[dict], None]):
        self.get, self.set = get, set_

    def state_dict(self):
        return self.get()

    def load_state_dict(self, state_dict) -> None:
        self.set(state_dict)


def rng_state() -> dict:
    state = {"torch": torch.get_rng_state(), "python": list(random.getstate()[1])}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    random.setstate((3, tuple(int(x) for x in state["python"]), None))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state(state["cuda"])


_BLOCK, _BLOCKS = 1 << 16, 64  # fingerprints read 64 blocks of 64 KiB per file (whole files up to 4 MiB)


def fingerprint(path: str | Path) -> dict:
    """Sizes and a sampled SHA-256 of a checkpoint directory's files or of one file.

    Each file contributes its name, size and 64 evenly spaced 64 KiB blocks (all of it when
    smaller than 4 MiB), so it costs at most 4 MiB of reading per file at any model size; any
    retraining, re-export or truncation changes it.
    """
    path = Path(path)
    files = sorted(f for f in path.rglob("*") if f.is_file()) if path.is_dir() else [path]
    digest, sizes = hashlib.sha256(), {}
    for f in files:
        name = str(f.relative_to(path)) if path.is_dir() else f.name
        size = f.stat().st_size
        sizes[name] = size
        digest.update(f"{name}\0{size}\0".encode())
        with f.open("rb") as stream:
            if size <= _BLOCK * _BLOCKS:
                digest.update(stream.read())
            else:
                for i in range(_BLOCKS):
                    stream.seek((size - _BLOCK) * i // (_BLOCKS - 1))
                    digest.update(stream.read(_BLOCK))
    return {"bytes": sum(sizes.values()), "files": len(sizes), "sha256_sampled": digest.hexdigest()}


def init_source(init_from: str | Path, warn: bool = True) -> Path:
    """The concrete source of ``run.init_from``: a run directory's selected checkpoint (the one its
    ``checkpoints/best`` names; without one, its newest complete checkpoint, with a warning), a checkpoint
    directory (or a ``best``/``latest`` file), or an exported .safetensors file (ValueError naming the path
    otherwise). Not verified by content: the trainer's ranks share that (:func:`verify_checkpoint`)."""
    source = Path(init_from)
    if source.suffix == ".safetensors":
        if not source.is_file():
            raise ValueError(f"{source} does not exist")
        return source.resolve()
    best = source / "checkpoints" / BEST
    if best.is_file():
        try:
            return model_checkpoint(best, verify=False).resolve()
        except (ValueError, KeyError, json.JSONDecodeError) as exc:
            why = f"its checkpoints/best is unusable ({exc})"
    else:
        why = "it has no checkpoints/best (it validated no checkpoint: checkpoint.best_metric, log.val_every)"
    newest = model_checkpoint(source, verify=False).resolve()
    if warn and (source / "checkpoints").is_dir():
        log.warning("run.init_from %s: %s; starting from its newest complete checkpoint, %s", source, why,
                    newest.name)
    return newest


def init_reference(source: Path) -> dict:
    """What ``init.json`` records of the init a checkpoint leaves its frozen modules to."""
    return {"path": str(source), "fingerprint": fingerprint(source)}


def read_init_reference(checkpoint: Path) -> dict | None:
    """A checkpoint's ``init.json`` (None when it holds every parameter itself)."""
    file = Path(checkpoint) / INIT
    return json.loads(file.read_text()) if file.is_file() else None


def verified_init(checkpoint: Path) -> Path | None:
    """The init that ``checkpoint`` takes its frozen modules from, checked against its fingerprint."""
    reference = read_init_reference(checkpoint)
    if reference is None:
        return None
    source = Path(reference["path"])
    where = f"checkpoint {checkpoint} stores only its trainable parameters; its frozen ones come from {source}"
    if not source.exists():
        raise FileNotFoundError(f"{where}, which no longer exists (was it moved? put it back at that path)")
    found = fingerprint(source)
    if found != reference["fingerprint"]:
        raise ValueError(f"{where}, which has changed since (recorded {reference['fingerprint']}, found {found}); "
                         f"restore the original or start a new run.dir from it")
    return source


def agreed(compute: Callable[[], object], rank: int) -> object:
    """``compute()`` on rank 0, its result (or its error, raised as RuntimeError) on every rank."""
    outcome: list = [None]
    if rank == 0:
        try:
            outcome = [("ok", compute())]
        except Exception as exc:  # told to every rank, so that none waits for rank 0
            outcome = [("error", f"{type(exc).__name__}: {exc}")]
    if dist.is_initialized() and dist.get_world_size() > 1:
        dist.broadcast_object_list(outcome, src=0)
    status, value = outcome[0]
    if status == "error":
        raise RuntimeError(value)
    return value


class Checkpointer:
    """Saves and finds checkpoints of one run directory; every method is called on every rank."""

    def __init__(self, run_dir: str | Path, cfg: CheckpointConfig, rank: int, world_size: int,
                 config_yaml: str | None = None):
        self.root = Path(run_dir) / "checkpoints"
        self.cfg, self.rank, self.world_size = cfg, rank, world_size
        self.config_yaml = config_yaml  # the run's resolved config, saved into every checkpoint
        self.init_reference: dict | None = None  # written as init.json when the model state leaves out frozen modules
        self.pending = None  # (future, step, tmp, final) of an async save in flight
        self.explicit = False  # whether the checkpoint resolve() returned was named by run.resume
        self.staging = None  # the future of its copy into CPU memory
        # Async saves talk over their own gloo group so that they never interleave with training collectives.
        self.async_group = dist.new_group(backend="gloo") if cfg.async_save else None
        on_gpu = torch.cuda.is_available()
        self.stager = DefaultStager(StagingOptions(use_pinned_memory=on_gpu, use_shared_memory=False,
                                                   use_async_staging=True, use_non_blocking_copy=on_gpu)
                                    ) if cfg.async_save else None

    # ------------------------------------------------------------------------------------ saving
    def save(self, step: int, states: dict[str, Stateful], native_save: Callable[[Path], None] | None = None,
             score: float | None = None) -> None:
        """Write checkpoint ``step``. ``native_save(dir)`` lets a backend with its own format (DeepSpeed) write
        beside the DCP entries; ``score`` is its value of ``checkpoint.best_metric`` (see :meth:`_update_best`)."""
        self.wait()
        final, tmp = self.root / step_name(step), self.root / f".tmp-{step_name(step)}"
        if self.rank == 0:
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir(parents=True)
        dist.barrier()
        if native_save is not None:
            native_save(tmp)
        writer = DigestingWriter(tmp, self.rank)  # hashes what it writes, in whichever thread writes
        if self.cfg.async_save and native_save is None:
            response = dcp.async_save(states, storage_writer=writer, process_group=self.async_group,
                                      async_stager=self.stager)
            if isinstance(response, AsyncSaveResponse):
                self.staging, future = response.staging_completion, response.upload_completion
            else:
                future = response
            self.pending = (future, step, tmp, final, score)
            return
        dcp.save(states, storage_writer=writer)
        if native_save is not None:
            dist.barrier()
            self._hash_native_files(tmp)
        dist.barrier()
        if self.rank == 0:
            self._publish(step, tmp, final, score)
        dist.barrier()

    def poll(self) -> None:
        """Publish a finished async save (cheap; call once per step)."""
        if self.pending is not None and self.pending[0].done():
            self.wait()

    def wait_staged(self) -> None:
        """Block until an async save in flight holds its own copy of the state (before the state changes)."""
        if self.staging is not None:
            self.staging.result()
            self.staging = None

    def wait(self) -> None:
        """Block until an async save in flight is written and published."""
        self.wait_staged()
        if self.pending is None:
            return
        future, step, tmp, final, score = self.pending
        self.pending = None
        future.result()  # the coordinator's future resolves after every rank has written
        if self.rank == 0:
            self._publish(step, tmp, final, score)
            log.info("async save of step %d published", step)

    def close(self) -> None:
        """Finish an async save in flight and release the staging buffers."""
        self.wait()
        if self.stager is not None:
            self.stager.close()
            self.stager = None

    def _publish(self, step: int, tmp: Path, final: Path, score: float | None = None) -> None:
        if self.config_yaml is not None:
            (tmp / CONFIG).write_text(self.config_yaml)
        if self.init_reference is not None:
            (tmp / INIT).write_text(json.dumps(self.init_reference, indent=1))
        write_complete(tmp, step, self.world_size,
                       {self.cfg.best_metric: score} if score is not None and self.cfg.best_metric else None)
        if final.exists():  # the same step saved again after a resume
            shutil.rmtree(final)
        os.replace(tmp, final)
        write_text_atomically(self.root / LATEST, final.name + "\n")
        self._update_best()
        self._prune()
        log.info("saved checkpoint %s", final)

    def _update_best(self) -> None:
        """Point ``checkpoints/best`` at the complete checkpoint with the best recorded ``checkpoint.best_metric``.

        Each checkpoint's score lives in its own complete.json, so ``best`` is a function of the checkpoints
        on disk: rewritten atomically after every save and after a branch (which moves newer ones away);
        the best checkpoint is never pruned.
        """
        metric = self.cfg.best_metric
        if not metric:
            return
        scored = [(read_meta(p)["score"][metric], p) for p in self.complete_steps()
                  if metric in read_meta(p).get("score", {})]
        scored = [(value, p) for value, p in scored if value is not None and value == value]  # not NaN
        if not scored:
            (self.root / BEST).unlink(missing_ok=True)
            return
        pick = min if self.cfg.best_mode == "min" else max
        value, path = pick(scored, key=lambda item: item[0])
        write_text_atomically(self.root / BEST, json.dumps({"checkpoint": path.name, "metric": metric,
                                                            "value": value, "mode": self.cfg.best_mode}) + "\n")

    def _hash_native_files(self, tmp: Path) -> None:
        """Hash the files a backend wrote itself (DeepSpeed's), each rank a share, into the ranks' digest files."""
        recorded = recorded_digests(tmp)
        native = sorted(str(p.relative_to(tmp)) for p in tmp.rglob("*")
                        if p.is_file() and str(p.relative_to(tmp)) not in recorded and not is_rank_file(p))
        dist.barrier()  # every rank has read the others' records before any adds to its own
        write_rank_digests(tmp, self.rank, native[self.rank::self.world_size])

    def best(self) -> Path | None:
        """The checkpoint ``checkpoints/best`` names, if any."""
        file = self.root / BEST
        return self.root / json.loads(file.read_text())["checkpoint"] if file.is_file() else None

    def _prune(self) -> None:
        recent = self.complete_steps()[-self.cfg.keep:]
        keep = set(recent) | {p for p in (self.best(),) if p is not None}
        oldest_kept = min(recent) if recent else None
        for p in self._steps():
            if p not in keep and (oldest_kept is None or p < oldest_kept):
                shutil.rmtree(p, ignore_errors=True)
        for stale in self.root.glob(".tmp-step_*"):
            if self.pending is None or stale != self.pending[2]:
                shutil.rmtree(stale, ignore_errors=True)

    def _steps(self) -> list[Path]:
        return sorted(p for p in self.root.glob("step_*") if p.is_dir())

    # ------------------------------------------------------------------------------------ finding and loading
    def resolve(self, resume: str) -> Path | None:
        """The checkpoint ``run.resume`` names; every rank gets the same answer.

        ``auto`` takes the newest complete checkpoint whose shared files (complete.json, ``.metadata``,
        everything but DCP's data files) match their digests; one that does not is set aside in
        ``checkpoints/bad/`` (each bad file and its reason logged) and the next newest is tried. The
        data files are verified while they load (:meth:`load`, :meth:`fall_back`). An explicit path that
        fails is an error naming its bad files. An explicit path applies to the first attempt of a launch
        only: a launcher restart (TORCHELASTIC_RESTART_COUNT > 0) continues from the newest checkpoint
        instead of redoing the work since that path.
        """
        if resume not in ("auto", "never") and os.environ.get("TORCHELASTIC_RESTART_COUNT", "0") != "0":
            resume = "auto"
        self.explicit = resume not in ("auto", "never")
        if resume == "never":
            return None
        try:
            if resume != "auto":
                path = Path(agreed(lambda: str(self._explicit(resume)), self.rank))
                problems = verify_checkpoint(path, self.rank, self.world_size, part="shared")
                if problems:
                    raise RuntimeError(f"run.resume={resume} is damaged: " + "; ".join(problems))
                agreed(lambda: self._adopt(path), self.rank)
                return path
            # The highest complete step, not `latest`: a crash between publishing a checkpoint and rewriting `latest`
            # must not cost the newest one (branches move newer checkpoints aside, see _adopt).
            candidates = agreed(lambda: [str(p) for p in reversed(self.complete_steps(warn=True))], self.rank)
        except RuntimeError as exc:
            raise RuntimeError(f"cannot resume: {exc}") from None
        for candidate in map(Path, candidates):
            problems = verify_checkpoint(candidate, self.rank, self.world_size, part="shared")
            if not problems:
                return candidate
            if self.rank == 0:
                self._set_aside(candidate, problems)
        return None

    def fall_back(self, damaged: DamagedCheckpoint) -> Path | None:
        """After :meth:`load` found ``damaged``: set it aside and return the next checkpoint to load (None: none
        is left that verifies). A checkpoint named explicitly by ``run.resume`` is an error instead."""
        if self.explicit:
            raise RuntimeError(f"cannot resume: run.resume={damaged.path} is damaged: " + "; ".join(damaged.problems))
        if self.rank == 0:
            self._set_aside(damaged.path, damaged.problems)
        return self.resolve("auto")

    def _set_aside(self, path: Path, problems: list[str]) -> None:
        """Move a checkpoint that failed verification to ``checkpoints/bad/`` (kept for inspection, out of every
        search: resume, keep-K, ``best``), with the reasons in its ``bad.json``."""
        for line in problems:
            log.error("checkpoint %s failed verification: %s", path.name, line)
        bad = self.root / BAD
        bad.mkdir(exist_ok=True)
        target, n = bad / path.name, 1
        while target.exists():  # the same step damaged again after a rerun
            target, n = bad / f"{path.name}.{n}", n + 1
        os.replace(path, target)
        write_text_atomically(target / "bad.json", json.dumps({"problems": problems}, indent=1))
        log.error("checkpoint %s set aside as %s; trying the next newest", path.name, target)
        latest = self.root / LATEST
        if latest.is_file() and latest.read_text().strip() == path.name:
            remaining = self.complete_steps()
            if remaining:
                write_text_atomically(latest, remaining[-1].name + "\n")
            else:
                latest.unlink()
        self._update_best()

    def complete_steps(self, warn: bool = False) -> list[Path]:
        """This run's checkpoints whose files all have the sizes complete.json records, oldest first."""
        complete = []
        for path in self._steps():
            problem = completeness_problem(path)
            if problem is None:
                complete.append(path)
            elif warn:
                log.warning("ignoring incomplete checkpoint %s: %s", path, problem)
        return complete

    def _adopt(self, path: Path) -> None:
        """Resuming this run from an older checkpoint branches it: newer ones move to checkpoints/abandoned/."""
        if path.parent.resolve() != self.root.resolve():
            return
        newer = [p for p in self._steps() if p.name > path.name]
        if newer:
            abandoned = self.root / "abandoned"
            abandoned.mkdir(exist_ok=True)
            for p in newer:
                os.replace(p, abandoned / p.name)
            log.warning("resuming from %s: the newer checkpoints %s moved to %s", path.name,
                        [p.name for p in newer], abandoned)
        write_text_atomically(self.root / LATEST, path.name + "\n")
        self._update_best()

    @staticmethod
    def _explicit(resume: str) -> Path:
        path = Path(resume)
        problem = completeness_problem(path)
        if problem:
            raise FileNotFoundError(f"run.resume={resume} is not a complete checkpoint: {problem}")
        return path

    def load(self, path: Path, states: dict[str, Stateful], native_load: Callable[[Path], None] | None = None) -> dict:
        """Load ``states`` (and a backend's native files) from checkpoint ``path``; returns its complete.json.

        :meth:`resolve` verified the shared files; this rank's share of DCP's data files is verified in a
        background thread while DCP reads them (the bytes come from storage once; the hashing takes another
        core), and the ranks agree on the outcome before anything trains: DamagedCheckpoint on every rank
        when a file differs (the states may then hold damaged values: load another checkpoint over them,
        :meth:`fall_back`), even if DCP failed on the damaged bytes first.
        """
        meta = read_meta(path)
        with ThreadPoolExecutor(1, thread_name_prefix="verify") as pool:
            verification = pool.submit(content_problems, path, self.rank, self.world_size, "data")
            failure = None
            try:
                if native_load is not None:
                    native_load(path)
                stored = set(dcp.FileSystemReader(str(path)).read_metadata().state_dict_metadata)
                for name, state in states.items():
                    if isinstance(state, OptimizerState):
                        state.expect(stored, f"{name}.")
                dcp.load(states, checkpoint_id=str(path))
            except (Exception, CheckpointException) as exc:  # DCP tells every rank of a rank's read error
                failure = exc
            problems = agreed_problems(path, verification.result(), self.rank, self.world_size, warn=False)
        if problems:
            raise DamagedCheckpoint(path, problems) from failure
        if failure is not None:
            raise failure
        return meta


def model_checkpoint(path: str | Path, verify: bool = True) -> Path:
    """A checkpoint directory, a run directory's newest complete checkpoint, or the one that a run's
    ``checkpoints/best`` or ``checkpoints/latest`` names; ValueError naming the path, or with ``verify`` naming
    the files whose content differs from their digests (a process group's ranks share that work through
    :func:`verify_checkpoint` instead)."""
    source = Path(path)
    if source.is_file() and source.name in (BEST, LATEST) and source.parent.name == "checkpoints":
        text = source.read_text().strip()
        source = source.parent / (json.loads(text)["checkpoint"] if source.name == BEST else text)
    if (source / "checkpoints").is_dir():
        complete = [c for c in sorted((source / "checkpoints").glob("step_*")) if not completeness_problem(c)]
        if not complete:
            raise ValueError(f"{source} is a run directory without a complete checkpoint")
        source = complete[-1]
    elif not source.is_dir():
        raise ValueError(f"{source} is not a checkpoint or run directory")
    elif problem := completeness_problem(source):
        raise ValueError(f"{source} is not a complete checkpoint: {problem}")
    if verify:
        refuse_damaged(source)
    return source


def consolidated_model_state(path: str | Path) -> dict[str, torch.Tensor]:
    """The full model parameters of a DCP checkpoint, by module name, read in one process (no process group).

    A checkpoint that leaves its frozen modules to its init (``init.json``) gets them from there,
    checked against the recorded fingerprint. Used by tools/export.py, the policy loader and the
    tests; it allocates the whole model once, on the CPU.
    """
    reader = dcp.FileSystemReader(str(path))
    metadata = reader.read_metadata().state_dict_metadata
    state = {key: torch.empty(md.size, dtype=md.properties.dtype) for key, md in metadata.items()
             if key.startswith("model.") and hasattr(md, "size")}
    if not state:
        raise ValueError(f"{path} holds no model parameters (is it a DCP checkpoint of this project?)")
    with warnings.catch_warnings():  # DCP warns that it loads in one process: that is the intent here
        warnings.filterwarnings("ignore", message="torch.distributed is disabled")
        dcp.load(state, storage_reader=reader)
    own = {key.removeprefix("model."): tensor for key, tensor in state.items()}
    source = verified_init(Path(path))
    if source is None:
        return own
    if source.suffix == ".safetensors":
        from safetensors.torch import load_file

        refuse_damaged_export(source)
        full = load_file(str(source))
    else:
        refuse_damaged(source)
        full = consolidated_model_state(source)
    unknown = sorted(own.keys() - full.keys())
    if unknown:
        raise ValueError(f"{path} holds parameters {unknown[:5]} that its init {source} does not")
    return {**full, **own}
