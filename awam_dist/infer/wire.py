"""The policy server's wire format: openpi's msgpack-numpy encoding, checked on the way in, never pickle.

Messages are msgpack, encoded as ``openpi_client.msgpack_numpy`` (openpi-client 0.1.2) encodes
them, so openpi's ``WebsocketClientPolicy`` and this project's client exchange the same bytes:

- a numpy array is the map ``{b"__ndarray__": True, b"data": raw C-order bytes, b"dtype":
  dtype.str (e.g. ``"<f4"``, ``"|u1"``), b"shape": [dims]}``, its keys msgpack bin, in that order;
- a numpy scalar is ``{b"__npgeneric__": True, b"data": value, b"dtype": dtype.str}``, except
  ``float64``, which msgpack packs as a plain float (it subclasses Python's float), as openpi's does;
- everything else is plain msgpack: str as str, bytes as bin, tuples as arrays.

Choices beyond openpi's format: only the dtypes of ``DTYPES`` travel (openpi refuses object,
void and complex; here anything else is refused too, e.g. strings and uint16), arrays are sent
little-endian (openpi sends the machine's order, little-endian on every machine it supports;
big-endian input is accepted and converted), a message is at most ``MAX_MESSAGE_BYTES``, an
array's byte count must match its dtype and shape, and :func:`unpack` returns writable
native-order copies (openpi's are read-only views of the message). Anything that is not plain
msgpack values and such arrays raises ``WireError``; nothing is ever unpickled.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

MAX_MESSAGE_BYTES = 64 * 1024 * 1024
MAX_NDIM = 32
DTYPES: dict[str, np.dtype] = {
    name: np.dtype(name).newbyteorder("<")
    for name in ("bool", "uint8", "int32", "int64", "float16", "float32", "float64")
}
# dtype.str as it may arrive ("<f4", ">f4", "|u1") -> the little-endian dtype it decodes to
_ACCEPTED: dict[str, np.dtype] = {
    dtype.newbyteorder(order).str: dtype for dtype in DTYPES.values() for order in "<>"
}
_ARRAY_KEYS = {b"__ndarray__", b"data", b"dtype", b"shape"}
_SCALAR_KEYS = {b"__npgeneric__", b"data", b"dtype"}
_PLAIN = (str, bytes, int, float, bool, type(None), np.ndarray, np.generic)


class WireError(ValueError):
    """A message that cannot be packed, or bytes that are not a valid message."""


def _allowed(dtype: np.dtype) -> np.dtype | None:
    return _ACCEPTED.get(dtype.str)


def _encode(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)):
        dtype = _allowed(obj.dtype)
        if dtype is None:
            raise WireError(f"cannot send an array of dtype {obj.dtype}; allowed dtypes: {', '.join(DTYPES)}")
        if isinstance(obj, np.generic):
            return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": dtype.str}
        return {b"__ndarray__": True, b"data": obj.astype(dtype, copy=False).tobytes(), b"dtype": dtype.str,
                b"shape": list(obj.shape)}
    raise WireError(f"cannot send an object of type {type(obj).__name__}")


def pack(obj: Any) -> bytes:
    """Encode ``obj`` (dicts with str keys, lists, tuples, str, bytes, numbers, None, numpy arrays and scalars)."""
    try:
        data = msgpack.packb(obj, default=_encode, use_bin_type=True)
    except WireError:
        raise
    except (TypeError, ValueError, OverflowError) as e:
        raise WireError(f"cannot pack message: {e}") from e
    if len(data) > MAX_MESSAGE_BYTES:
        raise WireError(f"message of {len(data)} bytes exceeds the limit of {MAX_MESSAGE_BYTES} bytes")
    return data


def _dtype(value: Any) -> np.dtype:
    dtype = _ACCEPTED.get(value) if isinstance(value, str) else None
    if dtype is None:
        raise WireError(f"array dtype {value!r} is not allowed; allowed dtypes: {', '.join(DTYPES)} "
                        "(as numpy's dtype.str, e.g. '<f4')")
    return dtype


def _array(fields: dict) -> np.ndarray:
    if set(fields) != _ARRAY_KEYS or fields[b"__ndarray__"] is not True:
        raise WireError(f"malformed array: expected the keys {sorted(k.decode() for k in _ARRAY_KEYS)}, "
                        f"got {sorted(str(k) for k in fields)}")
    wire_dtype, shape, data = fields[b"dtype"], fields[b"shape"], fields[b"data"]
    dtype = _dtype(wire_dtype)
    if not (isinstance(shape, list) and len(shape) <= MAX_NDIM and all(type(n) is int and n >= 0 for n in shape)):
        raise WireError(f"malformed array shape {shape!r}: expected at most {MAX_NDIM} non-negative ints")
    if not isinstance(data, bytes):
        raise WireError("malformed array: data is not bytes")
    expected = math.prod(shape) * dtype.itemsize
    if len(data) != expected:
        raise WireError(f"array of shape {tuple(shape)} and dtype {wire_dtype} needs {expected} bytes, "
                        f"got {len(data)}")
    array = np.frombuffer(data, dtype=np.dtype(wire_dtype)).reshape(shape)
    if dtype.kind == "b":  # any nonzero byte is True, as numpy's own bool casts read it
        return array.view(np.uint8) != 0
    return array.astype(dtype.newbyteorder("="))  # a writable native-order copy


def _scalar(fields: dict) -> np.generic:
    if set(fields) != _SCALAR_KEYS or fields[b"__npgeneric__"] is not True:
        raise WireError(f"malformed numpy scalar: expected the keys {sorted(k.decode() for k in _SCALAR_KEYS)}")
    dtype, value = _dtype(fields[b"dtype"]), fields[b"data"]
    if type(value) not in (int, float, bool):
        raise WireError(f"malformed numpy scalar: data is {type(value).__name__}, not a number")
    try:
        return dtype.newbyteorder("=").type(value)
    except (OverflowError, ValueError, TypeError) as e:
        raise WireError(f"numpy scalar {value!r} does not fit dtype {fields[b'dtype']}: {e}") from None


def _decode_map(fields: dict) -> Any:
    if b"__ndarray__" in fields:
        return _array(fields)
    if b"__npgeneric__" in fields:
        return _scalar(fields)
    return fields


def _refuse_ext(code: int, payload: bytes) -> Any:
    raise WireError(f"msgpack ext type {code} is not part of the protocol (arrays travel as __ndarray__ maps)")


def _check_plain(value: Any) -> None:
    """Refuse decoded values other than plain msgpack ones and arrays (msgpack decodes timestamps on its own)."""
    pending = [value]
    while pending:
        item = pending.pop()
        if isinstance(item, dict):
            pending.extend(item.values())
        elif isinstance(item, list):
            pending.extend(item)
        elif not isinstance(item, _PLAIN):
            raise WireError(f"a message may not hold a {type(item).__name__}")


def unpack(data: bytes) -> Any:
    """Decode one message (openpi's encoding); raises ``WireError`` on anything else."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError(f"expected a binary message, got {type(data).__name__}")
    if len(data) > MAX_MESSAGE_BYTES:
        raise WireError(f"message of {len(data)} bytes exceeds the limit of {MAX_MESSAGE_BYTES} bytes")
    try:
        out = msgpack.unpackb(data, raw=False, strict_map_key=True, object_hook=_decode_map, ext_hook=_refuse_ext)
    except WireError:
        raise
    except Exception as e:
        raise WireError(f"not a valid msgpack message: {type(e).__name__}: {e}") from e
    _check_plain(out)
    return out
