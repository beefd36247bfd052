"""The per-rank sample streams over webdataset tar shards: who reads what, shuffling, mixing, bad data, state.

The shard format and its writer are in :mod:`awam_dist.data.shard_format`, normalisation statistics in
:mod:`awam_dist.data.stats`, data set specs in :mod:`awam_dist.data.specs`.

**Who reads what.** The readers of a kind are the slots ``rank * W + worker`` of
``world_size * W`` (W = ``num_workers``, at least 1 slot per rank). In each epoch a source's
shard list (sorted glob result) is permuted from (seed, source, epoch) and slot ``s`` reads
shards ``s, s + n, s + 2n, ...`` of the permutation. A source with fewer shards than slots
is split by sample instead: every slot reads every shard and keeps the samples with
``(ordinal + shard index) % n == s``. Either way the slots of an epoch see disjoint samples
that cover it. Slots run their epochs independently (shard counts need not divide evenly).

**Shuffling and mixing.** Each (source, slot) keeps a shuffle buffer of ``buffer_size`` raw
samples (undecoded member bytes, so memory is about buffer_size x stored sample size per
source and slot): it is filled in read order and draw ``k`` takes entry
``hash(seed, source, slot, k) % len``. A stream mixes the sources of its kind by weight:
delivery ``k`` picks the source from ``hash(seed, kind, slot, k)`` and cumulative weights,
then validates that source's draws until one is good (so bad data does not shift the mix).
All randomness is counter-based (sha256 of the parts), so a position is a few integers.
Samples are decoded on the reading side (the worker, with workers); for training
(``batch_size`` set) they are collated there into whole micro-batches, which for a GPU run
stay uint8/float16 until they reach the device (:mod:`awam_dist.data.batches`).

**Bad data.** A sample that fails :func:`schema.validate` or lies in a truncated part of a
shard is skipped, counted (``bad_samples``) and logged with shard and key; ``max_bad_in_a_row``
consecutive bad samples on one slot raise :class:`TooManyBadSamples`. A shard that does not
open is logged and counted (``bad_shards``); a pattern that matches no file, or a slot's
whole epoch without one readable sample, raises :class:`DataSourceError` naming the paths.

**State.** ``SampleStream.state_dict()`` holds, per slot, each source's epoch, shard position,
next ordinal in the shard, draw counter and the buffer as references ``[epoch, shard position,
ordinal]`` (re-read from the shards on load), plus the mixing counter and bad counts. With
workers (``torch.utils.data.DataLoader`` over an IterableDataset, in order, so delivery ``k``
comes from worker ``k % W``) each worker sends its slot's state with every item (sample or
batch), so the saved state is exactly that of the items delivered, not of those prefetched; a loader
rebuilt at delivery ``k`` rotates its workers so that the first it serves is slot ``k % W``.
A stream loaded from a state continues the exact sequence. ``restart(position)`` serves a
different world size (or worker count): a fresh stream whose every hash also takes
``position`` (the trainer passes the step), a deterministic function of (seed, position,
world size, workers, rank); samples of the interrupted epoch may be seen again.
"""

from __future__ import annotations

import io
import logging
import random
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from awam_dist.config import Config, ModelConfig
from awam_dist.data.batches import DeviceCopy, collate, collate_host  # noqa: F401 (collate: for callers)
from awam_dist.data.sampler import ROBOT
from awam_dist.data.schema import KINDS, BadSample, validate
from awam_dist.data.shard_format import ShardUnreadable, iter_shard, read_groups
from awam_dist.data.specs import DataSourceError, SourceSpec, fingerprint
from awam_dist.data.stats import Normalizer, resolve_stats
from awam_dist.data.synthetic import sample_noise
from awam_dist.seeding import stable_seed

log = logging.getLogger(__name__)

STATE_VERSION = 2  # 2: items may be batches (batch_size in the state)
HASH_RANGE = 2.0 ** 63  # stable_seed returns 63-bit integers


class TooManyBadSamples(RuntimeError):
    """``max_bad_in_a_row`` consecutive samples of one reader were bad."""


# ----------------------------------------------------------------------------------------------------------- reading

@dataclass
class _Raw:
    """A sample as read: where it is, its member bytes, or why it is already known to be bad."""

    ref: tuple[int, int, int]  # epoch, shard position in that epoch's order, ordinal in the shard
    shard: str
    key: str
    members: dict | None
    error: str | None


class _SourceReader:
    """One source's samples for one reader slot: epochs of permuted shards through a shuffle buffer."""

    def __init__(self, spec: SourceSpec, paths: list[str], slot: int, slots: int, salt: tuple, buffer_size: int,
                 where: str, on_unreadable: Callable[[ShardUnreadable], None]):
        # ``salt`` is shared by all slots (the epoch's shard permutation must be the same for all of them);
        # buffer draws add the slot.
        self.spec, self.paths, self.slot, self.slots = spec, paths, slot, slots
        self.salt, self.buffer_size, self.where, self.on_unreadable = salt, max(1, buffer_size), where, on_unreadable
        self.split_by_sample = len(paths) < slots
        self.epoch = self.shard_pos = self.ordinal = self.draws = self.epoch_readable = 0
        self.buffer: list[_Raw] = []
        self._groups = None
        self._order: tuple[int, list[int]] = (-1, [])
        self._failures: list[str] = []

    def epoch_shards(self, epoch: int) -> list[int]:
        """Indices into ``paths`` that this slot reads in ``epoch``, in order."""
        if self._order[0] != epoch:
            order = list(range(len(self.paths)))
            random.Random(stable_seed(*self.salt, "shards", self.spec.name, epoch)).shuffle(order)
            self._order = (epoch, order if self.split_by_sample else order[self.slot::self.slots])
        return self._order[1]

    def _keep(self, shard_index: int) -> Callable[[int], bool] | None:
        if not self.split_by_sample:
            return None
        return lambda ordinal: (ordinal + shard_index) % self.slots == self.slot

    def _end_epoch(self) -> None:
        if self.epoch_readable == 0:
            shards = [self.paths[i] for i in self.epoch_shards(self.epoch)]
            if self._failures:
                reason = "none of its shards is readable: " + "; ".join(self._failures[:5])
            else:
                reason = (f"its shards hold no sample for this reader ({len(self.paths)} shards split by "
                          f"{'sample' if self.split_by_sample else 'shard'} over {self.slots} readers)")
            raise DataSourceError(f"data source '{self.spec.name}' ({', '.join(self.spec.shards)}), {self.where}, "
                                  f"epoch {self.epoch}: {reason}; shards: {', '.join(shards[:10])}")
        self.epoch += 1
        self.shard_pos = self.ordinal = self.epoch_readable = 0
        self._failures = []

    def _read(self) -> _Raw:
        """The next sample this slot owns, in read order (bad ones included, flagged)."""
        while True:
            order = self.epoch_shards(self.epoch)
            if self.shard_pos >= len(order):
                self._end_epoch()
                continue
            path = self.paths[order[self.shard_pos]]
            if self._groups is None:
                self._groups = iter_shard(path, self.ordinal, self._keep(order[self.shard_pos]))
            try:
                ordinal, key, members, error = next(self._groups)
            except StopIteration:
                self._groups = None
                self.shard_pos, self.ordinal = self.shard_pos + 1, 0
                continue
            except ShardUnreadable as exc:
                self._groups = None
                self.shard_pos, self.ordinal = self.shard_pos + 1, 0
                self._failures.append(str(exc))
                self.on_unreadable(exc)
                continue
            self.ordinal = ordinal + 1
            if members is None and error is None:
                continue  # another slot's sample
            self.epoch_readable += 1
            return _Raw((self.epoch, self.shard_pos, ordinal), path, key, members, error)

    def draw(self) -> _Raw:
        while len(self.buffer) < self.buffer_size:
            self.buffer.append(self._read())
        i = stable_seed(*self.salt, "buffer", self.spec.name, self.slot, self.draws) % len(self.buffer)
        self.draws += 1
        self.buffer[i], self.buffer[-1] = self.buffer[-1], self.buffer[i]
        return self.buffer.pop()

    def state_dict(self) -> dict:
        return {"epoch": self.epoch, "shard_pos": self.shard_pos, "ordinal": self.ordinal, "draws": self.draws,
                "epoch_readable": self.epoch_readable, "buffer": [list(raw.ref) for raw in self.buffer],
                "shards": len(self.paths), "fingerprint": fingerprint(self.paths)}

    def load_state_dict(self, state: dict) -> None:
        if state["shards"] != len(self.paths) or state["fingerprint"] != fingerprint(self.paths):
            raise ValueError(f"data source '{self.spec.name}' now has {len(self.paths)} shards (fingerprint "
                             f"{fingerprint(self.paths)}); the saved position is for {state['shards']} shards "
                             f"({state['fingerprint']}). An exact resume is impossible; restart(position) begins a "
                             "deterministic new sequence instead")
        for name in ("epoch", "shard_pos", "ordinal", "draws", "epoch_readable"):
            setattr(self, name, int(state[name]))
        self._groups = None
        refs = [tuple(int(v) for v in ref) for ref in state["buffer"]]
        orders = {epoch: list(self.epoch_shards(epoch)) for epoch in sorted({ref[0] for ref in refs})}
        wanted: dict[str, set[int]] = {}
        for epoch, pos, ordinal in refs:
            wanted.setdefault(self.paths[orders[epoch][pos]], set()).add(ordinal)
        found = {path: read_groups(path, ordinals) for path, ordinals in wanted.items()}
        self.buffer = []
        for epoch, pos, ordinal in refs:
            path = self.paths[orders[epoch][pos]]
            key, members, error = found[path].get(ordinal, (None, None, "the sample is gone from its shard"))
            if members is None and error is None:
                error = "the sample could not be re-read on resume"
            self.buffer.append(_Raw((epoch, pos, ordinal), path, key or f"#{ordinal}", members, error))


@dataclass
class _SlotPlan:
    """Everything one reader slot needs; picklable, so a DataLoader worker can build its slot from it."""

    kind: str
    cfg: ModelConfig
    sources: list[SourceSpec]
    paths: dict[str, list[str]]
    slot: int
    slots: int
    seed: int
    origin: int
    normalizer: Normalizer | None
    max_bad_in_a_row: int
    buffer_size: int
    affordance_optional: bool
    where: str
    batch_size: int | None = None
    compact: bool = False
    state: dict = field(default_factory=dict)


class _SlotStream:
    """The validated, normalised samples of one reader slot, its sources mixed by weight."""

    def __init__(self, plan: _SlotPlan):
        self.plan = plan
        shared = (plan.seed, plan.origin, plan.kind)
        self.readers = [_SourceReader(spec, plan.paths[spec.name], plan.slot, plan.slots, shared, plan.buffer_size,
                                      plan.where, self._unreadable) for spec in plan.sources]
        total = sum(spec.weight for spec in plan.sources)
        self.cumulative = np.cumsum([spec.weight / total for spec in plan.sources]).tolist()
        self.salt = (*shared, plan.slot)
        self.draws = self.bad_samples = self.bad_in_a_row = self.bad_shards = 0
        if plan.state:
            self.load_state_dict(plan.state)

    def _unreadable(self, exc: ShardUnreadable) -> None:
        self.bad_shards += 1
        log.warning("skipping unreadable shard (%d so far, %s): %s", self.bad_shards, self.plan.where, exc)

    def _pick(self) -> _SourceReader:
        u = stable_seed(*self.salt, "mix", self.draws) / HASH_RANGE
        self.draws += 1
        for reader, edge in zip(self.readers, self.cumulative):
            if u < edge:
                return reader
        return self.readers[-1]

    def next(self) -> dict:
        plan = self.plan
        reader = self._pick()
        while True:
            raw = reader.draw()
            try:
                if raw.error is not None:
                    raise BadSample(raw.error, raw.shard, raw.key)
                sample = validate(raw.members, plan.cfg, plan.kind, raw.shard, raw.key, plan.affordance_optional,
                                  compact=plan.compact)
            except BadSample as exc:
                self.bad_samples += 1
                self.bad_in_a_row += 1
                log.warning("skipping bad %s sample (%d so far, %s): %s", plan.kind, self.bad_samples, plan.where,
                            exc)
                if self.bad_in_a_row >= plan.max_bad_in_a_row:
                    raise TooManyBadSamples(f"{self.bad_in_a_row} bad {plan.kind} samples in a row ({plan.where}); "
                                            f"the last: {exc}") from None
                continue
            self.bad_in_a_row = 0
            if plan.normalizer is not None:
                sample = plan.normalizer(sample)
            sample.update(__key__=raw.key, __shard__=raw.shard, __source__=reader.spec.name, __epoch__=raw.ref[0])
            return sample

    def item(self) -> dict:
        """One sample, or with ``plan.batch_size`` that many collated (:func:`batches.collate_host`)."""
        if self.plan.batch_size is None:
            return self.next()
        return collate_host([self.next() for _ in range(self.plan.batch_size)])

    def state_dict(self) -> dict:
        return {"draws": self.draws, "bad_samples": self.bad_samples, "bad_in_a_row": self.bad_in_a_row,
                "bad_shards": self.bad_shards, "sources": {r.spec.name: r.state_dict() for r in self.readers}}

    def load_state_dict(self, state: dict) -> None:
        for name in ("draws", "bad_samples", "bad_in_a_row", "bad_shards"):
            setattr(self, name, int(state[name]))
        for reader in self.readers:
            reader.load_state_dict(state["sources"][reader.spec.name])


class _WorkerStreams(IterableDataset):
    """DataLoader worker ``j`` of ``W`` runs slot ``(j + rotation) % W`` forever, sending its state with each item."""

    def __init__(self, plans: list[_SlotPlan], rotation: int):
        self.plans, self.rotation = plans, rotation

    def __iter__(self):
        info = get_worker_info()
        if info is None:
            raise RuntimeError("_WorkerStreams runs inside DataLoader workers only")
        worker = (info.id + self.rotation) % info.num_workers
        slot = _SlotStream(self.plans[worker])
        while True:
            item = slot.item()
            yield worker, item, slot.state_dict()


class SampleStream:
    """The samples of one kind for one rank: an endless iterator of validated, typed sample dicts.

    ``sources``: entries ``{name, kind, shards, weight}`` (see :class:`SourceSpec`), all of one kind.
    A sample is ``{"meta": dict, "rgb": tensor, ...}`` (float32, see :mod:`schema`) plus
    provenance ``__key__``, ``__shard__``, ``__source__`` and ``__epoch__``. ``stats``: None, a
    statistics file (or a list of them) or a loaded mapping; used for robot samples only.
    ``num_workers`` 0 reads in this process; more uses that many DataLoader worker processes.
    ``batch_size``: None delivers samples; a number delivers batches of that many samples,
    collated by the reader (a worker) and, with ``compact``, kept in their stored dtypes (see
    :mod:`awam_dist.data.batches`).
    ``pin_memory``: the DataLoader pins what its workers deliver (for a CUDA device).
    """

    def __init__(self, sources: Sequence, rank: int, world_size: int, seed: int, cfg: ModelConfig, stats=None,
                 max_bad_in_a_row: int = 20, *, num_workers: int = 0, buffer_size: int = 64,
                 affordance_optional: bool = False, batch_size: int | None = None, pin_memory: bool = False,
                 compact: bool = True):
        specs = [SourceSpec.parse(s) for s in sources]
        if not specs:
            raise ValueError("SampleStream needs at least one data source")
        kinds = {s.kind for s in specs}
        if len(kinds) != 1:
            raise ValueError(f"one SampleStream reads one kind; sources {[s.name for s in specs]} have kinds {kinds}")
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            raise ValueError(f"data source names must be unique, got {names}")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} outside world size {world_size}")
        if max_bad_in_a_row < 1 or num_workers < 0 or (batch_size is not None and batch_size < 1):
            raise ValueError("max_bad_in_a_row and batch_size must be at least 1 and num_workers at least 0")
        self.kind = kinds.pop()
        self.specs, self.rank, self.world_size, self.seed, self.cfg = specs, rank, world_size, int(seed), cfg
        self.num_workers, self.buffer_size, self.max_bad_in_a_row = num_workers, buffer_size, max_bad_in_a_row
        self.affordance_optional, self.batch_size, self.pin_memory = affordance_optional, batch_size, pin_memory
        self.compact = compact and batch_size is not None
        self.paths = {s.name: s.expand() for s in specs}
        loaded = resolve_stats(stats)
        self.normalizer = Normalizer(loaded, cfg) if loaded is not None and self.kind == ROBOT else None
        self.origin = 0
        self.delivered = 0
        self._slot_states: list[dict] = [{} for _ in range(max(1, num_workers))]
        self._local: _SlotStream | None = None
        self._loader_iter = None

    @property
    def slots_per_rank(self) -> int:
        return max(1, self.num_workers)

    def _plan(self, worker: int) -> _SlotPlan:
        w = self.slots_per_rank
        where = f"rank {self.rank}/{self.world_size}" + (f" worker {worker}/{w}" if self.num_workers else "")
        return _SlotPlan(self.kind, self.cfg, self.specs, self.paths, self.rank * w + worker, self.world_size * w,
                         self.seed, self.origin, self.normalizer, self.max_bad_in_a_row, self.buffer_size,
                         self.affordance_optional, where, self.batch_size, self.compact,
                         self._slot_states[worker])

    def __iter__(self) -> SampleStream:
        return self

    def __next__(self) -> dict:
        """The next sample (or batch, with ``batch_size``)."""
        if self.num_workers == 0:
            if self._local is None:
                self._local = _SlotStream(self._plan(0))
            item = self._local.item()
        else:
            if self._loader_iter is None:
                plans = [self._plan(w) for w in range(self.num_workers)]
                loader = DataLoader(_WorkerStreams(plans, self.delivered % self.num_workers), batch_size=None,
                                    num_workers=self.num_workers, in_order=True, pin_memory=self.pin_memory)
                self._loader_iter = iter(loader)
            worker, item, state = next(self._loader_iter)
            if worker != self.delivered % self.num_workers:
                raise RuntimeError(f"DataLoader delivered worker {worker}'s item out of turn "
                                   f"(expected worker {self.delivered % self.num_workers})")
            self._slot_states[worker] = state
        self.delivered += 1
        return item

    def _states(self) -> list[dict]:
        if self._local is not None:
            return [self._local.state_dict()]
        return [dict(s) for s in self._slot_states]

    @property
    def bad_samples(self) -> int:
        """Bad samples skipped in all of this rank's delivered samples (cumulative over resumes)."""
        return sum(int(s.get("bad_samples", 0)) for s in self._states())

    @property
    def bad_shards(self) -> int:
        return sum(int(s.get("bad_shards", 0)) for s in self._states())

    def state_dict(self) -> dict:
        return {"version": STATE_VERSION, "kind": self.kind, "rank": self.rank, "world_size": self.world_size,
                "num_workers": self.num_workers, "batch_size": self.batch_size, "seed": self.seed,
                "origin": self.origin, "delivered": self.delivered, "sources": [s.name for s in self.specs], "slots": self._states()}

    def load_state_dict(self, state: dict) -> None:
        ours = self.state_dict()
        for name in ("version", "kind", "rank", "world_size", "num_workers", "batch_size", "seed", "sources"):
            if state.get(name) != ours[name]:
                raise ValueError(f"{self.kind} data state was saved with {name}={state.get(name)!r}, this stream has "
                                 f"{ours[name]!r}: an exact resume is impossible; use restart(position)")
        self.close()
        self.origin, self.delivered = int(state["origin"]), int(state["delivered"])
        self._slot_states = [dict(s) for s in state["slots"]]
        if self.num_workers == 0 and self._slot_states[0]:
            self._local = _SlotStream(self._plan(0))  # re-reads the buffers now, so a bad state fails here

    def restart(self, position: int) -> None:
        """A fresh, deterministic sequence salted with ``position`` (for a changed world size or worker count)."""
        self.close()
        self.origin, self.delivered = int(position), 0
        self._slot_states = [{} for _ in range(self.slots_per_rank)]

    def close(self) -> None:
        """Stop worker processes (a later ``next`` starts them again from the current state)."""
        if self._local is not None:
            self._slot_states = [self._local.state_dict()]
            self._local = None
        self._loader_iter = None  # the DataLoader iterator shuts its workers down when collected


# ------------------------------------------------------------------------------------------------- fixed samples

def read_samples(sources: Sequence, kind: str, cfg: ModelConfig, count: int, stats=None,
                 affordance_optional: bool = False, extra: Sequence[str] = ()) -> list[dict]:
    """The first ``count`` good samples of ``kind`` from ``sources``, in sorted shard order (e.g. a validation set).

    The same samples on every rank and in every run; bad ones are skipped (logged) as in training.
    ``extra`` names further ``.npy`` members to decode as they are (e.g. ``frames.npy``), if present.
    """
    specs = [s for s in (SourceSpec.parse(entry) for entry in sources) if s.kind == kind]
    normalize = Normalizer(resolve_stats(stats), cfg) if stats else None
    samples = []
    for path in [p for spec in specs for p in spec.expand()]:
        for _, key, members, error in iter_shard(path):
            try:
                if error is not None:
                    raise BadSample(error, path, key)
                sample = validate(members, cfg, kind, path, key, affordance_optional)
            except BadSample as exc:
                log.warning("skipped bad sample: %s", exc)
                continue
            if normalize is not None and kind == ROBOT:
                sample = normalize(sample)
            for name in extra:
                if name in members:
                    sample[name.split(".")[0]] = np.load(io.BytesIO(members[name]), allow_pickle=False)
            sample["__key__"] = key
            samples.append(sample)
            if len(samples) == count:
                return samples
    return samples


# ------------------------------------------------------------------------------------------------- trainer source

class ShardSource:
    """Micro-batches from webdataset shards, with :class:`~awam_dist.data.synthetic.SyntheticSource`'s interface.

    One :class:`SampleStream` per kind that ``sources`` names, delivering whole micro-batches of
    ``train.micro_batch_size`` samples collated by the reader (with workers, in the worker) in
    their stored dtypes. ``batch`` moves the next one of the kind to the device as float32
    (:mod:`awam_dist.data.batches`) and adds the per-sample 'noise' of :func:`sample_noise`,
    seeded by the global sample index exactly as the synthetic source does. Robot batches carry
    'action' and 'state', human batches neither.

    ``prefetch(step, micro, kind, device)`` reads the micro-batch that will be asked for next and
    starts its copy to the device (non-blocking), so that the ``batch`` call with the same
    arguments finds it there; ``state_dict`` stays that of the batches handed out, so a
    checkpoint taken with a batch in flight resumes with that batch. ``wait_s`` is the time spent
    blocked on the loader (the stream's ``next``) only: neither the copy nor the noise draws.
    ``pin_memory`` (default: when CUDA is available) pins the workers' batches; ``compact`` (the
    same default) keeps them uint8/float16 until the device. A CPU run (``compact`` False) has the
    readers decode to float32 instead: its device is the host, and the conversion is then the
    workers' work, not the training process's.
    """

    def __init__(self, cfg: Config, model, rank: int, world_size: int, sources: Sequence, *, stats=None,
                 num_workers: int = 0, max_bad_in_a_row: int = 20, buffer_size: int = 64,
                 affordance_optional: bool = False, pin_memory: bool | None = None, compact: bool | None = None):
        self.cfg, self.model, self.rank, self.world_size = cfg, model, rank, world_size
        self.batch_size = cfg.train.micro_batch_size
        self.cursor = 0  # micro-batches served
        self.wait_s = 0.0
        pin_memory = torch.cuda.is_available() if pin_memory is None else pin_memory
        compact = torch.cuda.is_available() if compact is None else compact
        specs = [SourceSpec.parse(s) for s in sources]
        stats = resolve_stats(stats)
        self.streams = {kind: SampleStream([s for s in specs if s.kind == kind], rank, world_size, cfg.run.seed,
                                           cfg.model, stats, max_bad_in_a_row, num_workers=num_workers,
                                           buffer_size=buffer_size, affordance_optional=affordance_optional,
                                           batch_size=self.batch_size, pin_memory=pin_memory and num_workers > 0,
                                           compact=compact)
                        for kind in KINDS if any(s.kind == kind for s in specs)}
        if not self.streams:
            raise ValueError("ShardSource needs at least one data source")
        self._ahead: tuple[tuple[int, int, str], DeviceCopy, dict] | None = None  # prefetched, with state before

    @classmethod
    def from_config(cls, cfg: Config, model, rank: int, world_size: int) -> ShardSource:
        """From ``data.sources``, ``data.stats``, ``data.num_workers``, ``data.max_bad_in_a_row``,
        ``data.shuffle_buffer``, ``data.affordance_optional``, ``data.holdout`` and ``data.human_subset``
        (data/subset.py: the held-out shards never train); memory is pinned for a CUDA run."""
        from awam_dist.data.subset import holdout_split, with_human_subset  # it builds on SourceSpec

        data = cfg.data
        cuda = torch.cuda.is_available() and cfg.dist.device != "cpu"
        sources = with_human_subset(holdout_split(data.sources, data.holdout)[0], data.human_subset)
        return cls(cfg, model, rank, world_size, sources, stats=list(data.stats) or None,
                   num_workers=data.num_workers, max_bad_in_a_row=data.max_bad_in_a_row,
                   buffer_size=data.shuffle_buffer, affordance_optional=data.affordance_optional,
                   pin_memory=cuda, compact=cuda)

    def _stream(self, kind: str) -> SampleStream:
        if kind not in self.streams:
            raise DataSourceError(f"a {kind} micro-batch was asked for but no data source has kind '{kind}' "
                                  f"(sources cover: {', '.join(self.streams)})")
        return self.streams[kind]

    def _read(self, kind: str, device) -> DeviceCopy:
        stream = self._stream(kind)
        start = time.perf_counter()
        host = next(stream)
        self.wait_s += time.perf_counter() - start
        return DeviceCopy(host, device)

    def prefetch(self, step: int, micro: int, kind: str, device: torch.device) -> None:
        """Read the micro-batch ``batch(step, micro, kind, device)`` will return and start its copy (see above)."""
        if self._ahead is None and kind in self.streams:
            before = self.streams[kind].state_dict()
            self._ahead = ((step, micro, kind), self._read(kind, device), before)

    def batch(self, step: int, micro: int, kind: str, device: torch.device) -> dict:
        """This rank's micro-batch: collated samples plus 'text_mask' and the per-sample 'noise' draws."""
        if self._ahead is not None:
            wanted, copy, _ = self._ahead
            if wanted != (step, micro, kind):
                raise RuntimeError(f"micro-batch (step, micro, kind) {wanted} was prefetched but "
                                   f"{(step, micro, kind)} was asked for")
            self._ahead = None
        else:
            copy = self._read(kind, device)
        batch = copy.take()
        first = self.rank * self.batch_size
        batch["noise"] = sample_noise(self.model, self.cfg.run.seed, step, micro,
                                      range(first, first + self.batch_size), device)
        self.cursor += 1
        return batch

    @property
    def bad_samples(self) -> int:
        """Bad samples skipped in the batches handed out (cumulative over resumes)."""
        return sum(int(slot.get("bad_samples", 0)) for stream in self.state_dict()["streams"].values()
                   for slot in stream["slots"])

    def state_dict(self) -> dict:
        """The position after the batches handed out (a prefetched batch is not yet one of them)."""
        streams = {kind: stream.state_dict() for kind, stream in self.streams.items()}
        if self._ahead is not None:
            streams[self._ahead[0][2]] = self._ahead[2]
        return {"cursor": self.cursor, "rank": self.rank, "world_size": self.world_size, "streams": streams}

    def load_state_dict(self, state: dict) -> None:
        if sorted(state["streams"]) != sorted(self.streams):
            raise ValueError(f"data state has streams {sorted(state['streams'])}, this source {sorted(self.streams)}")
        self._ahead = None
        self.cursor = int(state["cursor"])
        for kind, stream in self.streams.items():
            stream.load_state_dict(state["streams"][kind])

    def restart(self, step: int) -> None:
        """Position after ``step`` optimiser steps on a changed world size: every stream restarts salted by ``step``."""
        self._ahead = None
        self.cursor = step * self.cfg.train.grad_accum
        for stream in self.streams.values():
            stream.restart(step)

    def close(self) -> None:
        self._ahead = None
        for stream in self.streams.values():
            stream.close()
