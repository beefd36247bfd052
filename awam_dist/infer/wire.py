"""The policy server's wire format: msgpack with numpy arrays as an ext type, never pickle.

An array travels as msgpack ext type ``ARRAY_EXT`` whose payload is the msgpack list
``[dtype name, shape, raw little-endian C-order bytes]``. Only the dtypes of ``DTYPES`` are
accepted; numpy scalars are sent as Python scalars. Anything that does not decode to plain
msgpack values and whitelisted arrays raises ``WireError``.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

ARRAY_EXT = 1
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
MAX_NDIM = 32
DTYPES: dict[str, np.dtype] = {
    name: np.dtype(name).newbyteorder("<")
    for name in ("bool", "uint8", "int32", "int64", "float16", "float32", "float64")
}


class WireError(ValueError):
    """A message that cannot be packed, or bytes that are not a valid message."""


def _dtype_name(dtype: np.dtype) -> str | None:
    for name, allowed in DTYPES.items():
        if dtype == allowed or dtype == allowed.newbyteorder(">"):
            return name
    return None


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        name = _dtype_name(obj.dtype)
        if name is None:
            raise WireError(f"cannot send an array of dtype {obj.dtype}; allowed dtypes: {', '.join(DTYPES)}")
        data = np.ascontiguousarray(obj, dtype=DTYPES[name]).tobytes()
        return msgpack.ExtType(ARRAY_EXT, msgpack.packb([name, list(obj.shape), data], use_bin_type=True))
    if isinstance(obj, np.generic) and _dtype_name(obj.dtype) is not None:
        return obj.item()
    raise WireError(f"cannot send an object of type {type(obj).__name__}")


def pack(obj: Any) -> bytes:
    """Encode ``obj`` (dicts with str keys, lists, tuples, str, bytes, numbers, None, numpy arrays)."""
    try:
        data = msgpack.packb(obj, default=_default, use_bin_type=True)
    except WireError:
        raise
    except (TypeError, ValueError, OverflowError) as e:
        raise WireError(f"cannot pack message: {e}") from e
    if len(data) > MAX_MESSAGE_BYTES:
        raise WireError(f"message of {len(data)} bytes exceeds the limit of {MAX_MESSAGE_BYTES} bytes")
    return data


def _ext_hook(code: int, payload: bytes) -> np.ndarray:
    if code != ARRAY_EXT:
        raise WireError(f"unknown msgpack ext type {code}")
    try:
        fields = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as e:
        raise WireError(f"malformed array payload: {e}") from e
    if not (isinstance(fields, list) and len(fields) == 3):
        raise WireError("malformed array payload: expected [dtype, shape, data]")
    name, shape, data = fields
    if not isinstance(name, str) or name not in DTYPES:
        raise WireError(f"array dtype {name!r} is not allowed; allowed dtypes: {', '.join(DTYPES)}")
    if not (
        isinstance(shape, list)
        and len(shape) <= MAX_NDIM
        and all(type(n) is int and n >= 0 for n in shape)
    ):
        raise WireError(f"malformed array shape {shape!r}: expected at most {MAX_NDIM} non-negative ints")
    if not isinstance(data, bytes):
        raise WireError("malformed array payload: data is not bytes")
    dtype = DTYPES[name]
    expected = math.prod(shape) * dtype.itemsize
    if len(data) != expected:
        raise WireError(f"array of shape {tuple(shape)} and dtype {name} needs {expected} bytes, got {len(data)}")
    # A writable native-order copy: frombuffer alone would be read-only and alias the message.
    return np.frombuffer(data, dtype=dtype).reshape(shape).astype(dtype.newbyteorder("="))


def unpack(data: bytes) -> Any:
    """Decode bytes produced by ``pack``; raises ``WireError`` on anything else."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError(f"expected a binary message, got {type(data).__name__}")
    if len(data) > MAX_MESSAGE_BYTES:
        raise WireError(f"message of {len(data)} bytes exceeds the limit of {MAX_MESSAGE_BYTES} bytes")
    try:
        return msgpack.unpackb(data, raw=False, strict_map_key=True, ext_hook=_ext_hook)
    except WireError:
        raise
    except Exception as e:
        raise WireError(f"not a valid msgpack message: {type(e).__name__}: {e}") from e
