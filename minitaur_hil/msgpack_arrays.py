"""msgpack with numpy arrays as raw little-endian bytes: the one codec of the job links (``system.wire``, and
through it the spool and inbox files) and of the log writer's pipe (``logs.process_recorder``). Never pickle.

An array travels as the map ``{"__nd__": True, "dtype": "<f4", "shape": [T, 112], "data": <bytes>}``. The
sender refuses a dtype outside :data:`ALLOWED_DTYPES` (object, string or structured arrays) with
:class:`ArrayCodecError`; the receiver rebuilds an array with ``numpy.frombuffer`` only after checking the dtype
against the allow-list, the shape (at most :data:`MAX_ARRAY_DIMS` non-negative ints) and the byte count
against the shape, and copies it, so that receivers own writable arrays and a hostile message raises
:class:`ArrayCodecError` instead of executing anything or allocating without bound.

numpy scalars travel as Python numbers, and sets as lists (as the JSON log encoder, ``logs.codec``, writes
them). Depends on msgpack and numpy only.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

# Only plain numeric dtypes: object dtypes would reintroduce arbitrary deserialisation.
ALLOWED_DTYPES = frozenset({"<f8", "<f4", "<i8", "<i4", "<i2", "|i1", "<u8", "<u4", "<u2", "|u1", "|b1"})
MAX_ARRAY_DIMS = 8
_ND_KEY = "__nd__"


class ArrayCodecError(ValueError):
    """An array that cannot be encoded, or a message whose array does not decode to what a sender may send."""


def _encode_default(value: object) -> object:
    if isinstance(value, np.ndarray):
        array = np.ascontiguousarray(value)
        if array.dtype.byteorder == ">":
            array = array.astype(array.dtype.newbyteorder("<"))
        dtype = array.dtype.str
        if dtype not in ALLOWED_DTYPES:
            raise ArrayCodecError(f"array dtype {dtype!r} is not allowed (allowed: {sorted(ALLOWED_DTYPES)})")
        return {_ND_KEY: True, "dtype": dtype, "shape": list(array.shape), "data": array.tobytes()}
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, set | frozenset):
        return list(value)
    raise TypeError(f"cannot encode a value of type {type(value).__name__}")


def _decode_hook(obj: dict[Any, Any]) -> object:
    if obj.get(_ND_KEY) is not True:
        return obj
    dtype, shape, data = obj.get("dtype"), obj.get("shape"), obj.get("data")
    if not isinstance(dtype, str) or dtype not in ALLOWED_DTYPES:
        raise ArrayCodecError(f"array dtype {dtype!r} is not allowed"[:200])
    if (
        not isinstance(shape, list)
        or len(shape) > MAX_ARRAY_DIMS
        or not all(type(n) is int and n >= 0 for n in shape)
    ):
        raise ArrayCodecError(f"array with malformed shape {shape!r}"[:200])
    if not isinstance(data, bytes):
        raise ArrayCodecError("array without a bytes payload")
    # Python integers: an int64 product could wrap around to match a short payload.
    expected = math.prod(shape) * np.dtype(dtype).itemsize
    if expected != len(data):
        raise ArrayCodecError(
            f"array of shape {shape} and dtype {dtype} needs {expected} bytes, got {len(data)}"
        )
    # frombuffer gives a read-only view of the message; copy so receivers own writable arrays.
    return np.frombuffer(data, dtype=dtype).reshape(shape).copy()


def packb(value: object) -> bytes:
    """``value`` (plain values, numpy arrays and scalars) as msgpack bytes.

    :raises ArrayCodecError: for an array of a dtype outside :data:`ALLOWED_DTYPES`.
    :raises TypeError: for a value msgpack cannot carry.
    """
    packed: bytes = msgpack.packb(value, default=_encode_default, use_bin_type=True)
    return packed


def unpackb(payload: bytes, *, max_bytes: int) -> Any:
    """One value from :func:`packb`'s bytes. Raises :class:`ArrayCodecError` for a malformed array, and
    msgpack's own exceptions (several unrelated types) for corrupt msgpack; the caller wraps both."""
    return msgpack.unpackb(
        payload, object_hook=_decode_hook, raw=False, strict_map_key=True, max_bin_len=max_bytes
    )


def unpacker(*, max_buffer_bytes: int) -> msgpack.Unpacker:
    """A streaming unpacker for a sequence of :func:`packb` values (iterating it raises
    :class:`ArrayCodecError` at a malformed array)."""
    return msgpack.Unpacker(
        object_hook=_decode_hook, raw=False, strict_map_key=True, max_buffer_size=max_buffer_bytes
    )
