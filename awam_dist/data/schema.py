"""The shard sample format (docs/design.md#shard-format) in one place, and the check every sample passes on load.

A sample is the group of tar members that share a key, named ``<key>.<member>`` as webdataset
does. Shapes come from :mod:`awam_dist.shapes` (``C`` latent channels,
``h x w`` latent grid, ``H x W`` frame size, ``S = history_slots + future_slots`` latent
slots, ``F = future_slots``, ``T = F * frames_per_slot`` affordance fields)::

    member       dtypes accepted               shape                          human  robot
    meta.json    UTF-8 JSON object              -                              yes    yes
    rgb.npy      float16 | float32              [C, S, h, w]                   yes    yes
    heat.npy     float16 | float32              [C, F, h, w]                   yes*   yes**
    afd.npy      uint8 | float16 (in [0, 1])    [T, H, W]                      yes*   yes**
    text.npy     float16 | float32              [L, text_dim], 1 <= L <= max   yes    yes
    state.npy    float16 | float32 | float64    [state_dim]                    -      yes***
    action.npy   float16 | float32 | float64    [chunk, action_dim]            -      yes***

    *   only when the model has that stream (``streams.afd`` / ``streams.heat``)
    **  as *, unless ``affordance_optional`` (Stage II robot samples may lack them)
    *** only when the Action Expert is enabled

Every array decodes to float32: uint8 affordance fields are divided by 255, float16 ones must
already lie in [0, 1]; state and action may be float64 because raw robot logs often are.
The training loader decodes ``compact`` instead (stored dtypes kept until the device, see
data/batches.py).

``meta.json`` holds ``source`` ("human" | "robot", must equal the kind of the stream that
reads it), ``dataset`` (non-empty; the key of the normalisation statistics), ``embodiment``,
``instruction`` (strings), ``fps`` (a positive number) and ``frames`` (the clip's
``(S - 1) * frames_per_slot + 1`` frame indices in its source episode, non-negative and
non-decreasing, so padding by repeating the first frame is allowed). Other fields are kept.

Decoding uses ``np.load(..., allow_pickle=False)`` and ``json`` only. A member with any other
extension (``.pyd``, ``.pth``, ``.pickle``, ...) makes the sample bad without being read,
and an object array inside an ``.npy`` member fails to load. Unknown ``.npy``/``.json``
members (and ``state``/``action`` of a human sample) are ignored, not decoded, so builders
may add members without breaking older readers.
"""

from __future__ import annotations

import io
import json
import math
from dataclasses import dataclass

import numpy as np
import torch

from awam_dist.config import ModelConfig
from awam_dist.data.sampler import HUMAN, ROBOT
from awam_dist.shapes import clip_frames, sample_shapes

KINDS = (HUMAN, ROBOT)

META = "meta.json"
MEMBERS = {"meta": META, "rgb": "rgb.npy", "heat": "heat.npy", "afd": "afd.npy", "text": "text.npy",
           "state": "state.npy", "action": "action.npy"}
DECODED_EXTENSIONS = ("npy", "json")

LATENT_DTYPES = ("float16", "float32")
AFD_DTYPES = ("uint8", "float16")
PROPRIO_DTYPES = ("float16", "float32", "float64")

META_STRINGS = ("dataset", "embodiment", "instruction")


class BadSample(ValueError):
    """A sample that cannot be used; the message names the member (if one is at fault), shard and key."""

    def __init__(self, reason: str, shard: str = "?", key: str = "?", member: str | None = None):
        self.reason, self.shard, self.key, self.member = reason, shard, key, member
        where = f"member '{member}' of " if member else ""
        super().__init__(f"{where}sample '{key}' in shard {shard}: {reason}")

    def __reduce__(self):  # so it survives the trip out of a DataLoader worker
        return type(self), (self.reason, self.shard, self.key, self.member)


@dataclass(frozen=True)
class MemberSpec:
    """One array member: its name in the decoded sample, tar suffix, accepted dtypes and shape.

    ``None`` in ``shape`` is the variable text length, bounded by ``max_len``."""

    name: str
    member: str
    dtypes: tuple[str, ...]
    shape: tuple[int | None, ...]
    required: bool
    max_len: int = 0


def sample_spec(cfg: ModelConfig, kind: str, affordance_optional: bool = False) -> list[MemberSpec]:
    """The array members a sample of ``kind`` is read for (meta.json is always required besides)."""
    if kind not in KINDS:
        raise ValueError(f"sample kind must be one of {KINDS}, got {kind!r}")
    shapes = sample_shapes(cfg)
    optional_afd = affordance_optional and kind == ROBOT
    specs = [
        MemberSpec("rgb", MEMBERS["rgb"], LATENT_DTYPES, shapes["clip"], True),
        MemberSpec("text", MEMBERS["text"], LATENT_DTYPES, (None, *shapes["text"]), True, cfg.max_text_tokens),
    ]
    if cfg.streams.afd:
        specs.append(MemberSpec("afd", MEMBERS["afd"], AFD_DTYPES, shapes["fields"], not optional_afd))
    if cfg.streams.heat:
        specs.append(MemberSpec("heat", MEMBERS["heat"], LATENT_DTYPES, shapes["heat"], not optional_afd))
    if kind == ROBOT and cfg.action.enabled:
        specs.append(MemberSpec("state", MEMBERS["state"], PROPRIO_DTYPES, shapes["state"], True))
        specs.append(MemberSpec("action", MEMBERS["action"], PROPRIO_DTYPES, shapes["action"], True))
    return specs


def extension(member: str) -> str:
    return member.rsplit(".", 1)[-1].lower() if "." in member else ""


def decode_meta(raw: bytes, cfg: ModelConfig, kind: str, shard: str, key: str) -> dict:
    def bad(reason):
        return BadSample(reason, shard, key, META)

    try:
        meta = json.loads(bytes(raw).decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise bad(f"not valid UTF-8 JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise bad(f"must hold a JSON object, not {type(meta).__name__}")
    for name in ("source", *META_STRINGS, "fps", "frames"):
        if name not in meta:
            raise bad(f"field '{name}' is missing")
    if meta["source"] not in KINDS:
        raise bad(f"field 'source' must be one of {KINDS}, got {meta['source']!r}")
    if meta["source"] != kind:
        raise bad(f"meta says source '{meta['source']}' but the sample is read as a {kind} sample")
    for name in META_STRINGS:
        if not isinstance(meta[name], str):
            raise bad(f"field '{name}' must be a string")
    if not meta["dataset"]:
        raise bad("field 'dataset' is empty")
    fps = meta["fps"]
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) or fps <= 0:
        raise bad(f"field 'fps' must be a positive number, got {fps!r}")
    frames, expected = meta["frames"], clip_frames(cfg)
    if (not isinstance(frames, list) or len(frames) != expected
            or not all(isinstance(f, int) and not isinstance(f, bool) and f >= 0 for f in frames)):
        raise bad(f"field 'frames' must list {expected} non-negative integer frame indices")
    if any(b < a for a, b in zip(frames, frames[1:])):
        raise bad("field 'frames' must be non-decreasing")
    return meta


def decode_array(raw: bytes, spec: MemberSpec, shard: str, key: str, compact: bool = False) -> torch.Tensor:
    """One ``.npy`` member as a float32 tensor, after every check of its spec.

    ``compact`` keeps latents, text and fields in their stored dtype (float16 / uint8 stay so; see
    data/batches.py); state and action are float32 either way."""
    def bad(reason):
        return BadSample(reason, shard, key, spec.member)

    try:
        array = np.load(io.BytesIO(raw), allow_pickle=False)
    except Exception as exc:  # numpy raises ValueError, OSError, EOFError, ... for bad bytes
        raise bad(f"not a readable .npy array without pickle ({type(exc).__name__}: {exc})") from None
    if not isinstance(array, np.ndarray):  # np.load returns an NpzFile for a zip archive
        raise bad(f"holds {type(array).__name__}, not an .npy array")
    if array.dtype.name not in spec.dtypes:
        raise bad(f"dtype {array.dtype.name}, expected one of {', '.join(spec.dtypes)}")
    fits = array.ndim == len(spec.shape) and all(want is None or got == want
                                                 for got, want in zip(array.shape, spec.shape))
    if not fits:
        want = ", ".join("L" if d is None else str(d) for d in spec.shape)
        raise bad(f"shape {list(array.shape)}, expected [{want}]")
    if None in spec.shape:
        length = array.shape[spec.shape.index(None)]
        if not 1 <= length <= spec.max_len:
            raise bad(f"length {length} outside [1, {spec.max_len}]")
    if array.dtype.kind == "f" and not np.isfinite(array).all():
        raise bad("holds NaN or inf")
    if spec.name == "afd" and array.dtype != np.uint8 and (array.min() < 0 or array.max() > 1):
        raise bad(f"values in [{float(array.min())}, {float(array.max())}], expected [0, 1]")
    if compact and spec.dtypes != PROPRIO_DTYPES:
        return torch.from_numpy(array.astype(array.dtype))  # as stored; astype copies, so the tensor owns it
    if array.dtype == np.uint8:
        return torch.from_numpy(array.astype(np.float32) / 255.0)
    return torch.from_numpy(array.astype(np.float32))


def validate(sample: dict, cfg: ModelConfig, kind: str, shard: str, key: str,
             affordance_optional: bool = False, compact: bool = False) -> dict:
    """Decode and check one sample given as ``{member suffix: bytes}`` (e.g. ``{"rgb.npy": b"..."}``).

    Returns ``{"meta": dict, name: float32 tensor, ...}`` for the members of :func:`sample_spec`
    that are present; raises :class:`BadSample` naming member, shard and key on the first
    problem. Entries whose name starts with ``__`` (webdataset's ``__key__``, ``__url__``) are
    bookkeeping and ignored. ``compact``: as :func:`decode_array`.
    """
    members = {name.lower(): raw for name, raw in sample.items() if not name.startswith("__")}
    for name in members:
        if extension(name) not in DECODED_EXTENSIONS:
            raise BadSample(f"member type '.{extension(name)}' is not accepted (only .npy and .json are decoded; "
                            "pickle-based formats never are)", shard, key, name)
    specs = sample_spec(cfg, kind, affordance_optional)
    if META not in members:
        raise BadSample("missing", shard, key, META)
    out = {"meta": decode_meta(members[META], cfg, kind, shard, key)}
    for spec in specs:
        if spec.member in members:
            out[spec.name] = decode_array(members[spec.member], spec, shard, key, compact)
        elif spec.required:
            raise BadSample("missing", shard, key, spec.member)
    return out
