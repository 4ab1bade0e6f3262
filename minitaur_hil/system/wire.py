"""The wire format between jobs: msgpack envelopes with raw little-endian array bytes. Never pickle.

An array travels as ``{"__nd__": True, "dtype": "<f4", "shape": [T, 112], "data": <bytes>}``. The receiver
rebuilds it with ``numpy.frombuffer`` only after checking the dtype against an allow-list and the byte count
against the shape, so a malformed or hostile message raises :class:`WireError` instead of executing anything
or allocating without bound.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import msgpack
import numpy as np

PROTOCOL_VERSION = 1

# Only plain numeric dtypes cross the wire; object dtypes would reintroduce arbitrary deserialisation.
ALLOWED_DTYPES = frozenset({"<f8", "<f4", "<i8", "<i4", "<i2", "|i1", "<u8", "<u4", "<u2", "|u1", "|b1"})
MAX_MESSAGE_BYTES = 256 * 1024 * 1024
MAX_ARRAY_DIMS = 8
_ND_KEY = "__nd__"


class WireError(ValueError):
    """A message that does not decode to a well-formed envelope."""


def _encode_default(obj: object) -> object:
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj)
        if arr.dtype.byteorder == ">":
            arr = arr.astype(arr.dtype.newbyteorder("<"))
        dtype = arr.dtype.str
        if dtype not in ALLOWED_DTYPES:
            raise WireError(f"dtype {dtype} cannot cross the wire (allowed: {sorted(ALLOWED_DTYPES)})")
        return {_ND_KEY: True, "dtype": dtype, "shape": list(arr.shape), "data": arr.tobytes()}
    if isinstance(obj, np.generic):
        return obj.item()
    raise WireError(f"type {type(obj).__name__} cannot cross the wire")


def _decode_hook(obj: dict[Any, Any]) -> object:
    if obj.get(_ND_KEY) is not True:
        return obj
    dtype = obj.get("dtype")
    shape = obj.get("shape")
    data = obj.get("data")
    if not isinstance(dtype, str) or dtype not in ALLOWED_DTYPES:
        raise WireError(f"array with disallowed dtype {dtype!r}")
    if (
        not isinstance(shape, list)
        or len(shape) > MAX_ARRAY_DIMS
        or not all(type(n) is int and n >= 0 for n in shape)
    ):
        raise WireError(f"array with malformed shape {shape!r}"[:200])
    if not isinstance(data, bytes):
        raise WireError("array without a bytes payload")
    # Python integers: an int64 product could wrap around to match a short payload.
    expected = math.prod(shape) * np.dtype(dtype).itemsize
    if expected != len(data):
        raise WireError(f"array of shape {shape} and dtype {dtype} needs {expected} bytes, got {len(data)}")
    # frombuffer gives a read-only view of the message; copy so receivers own writable arrays.
    return np.frombuffer(data, dtype=dtype).reshape(shape).copy()


def pack(message: Mapping[str, Any]) -> bytes:
    """Serialise an envelope (a dict of plain values and numpy arrays)."""
    return msgpack.packb(dict(message), default=_encode_default, use_bin_type=True)  # type: ignore[no-any-return]


def unpack(payload: bytes) -> dict[str, Any]:
    """Deserialise an envelope; raises :class:`WireError` on anything malformed."""
    if len(payload) > MAX_MESSAGE_BYTES:
        raise WireError(f"message of {len(payload)} bytes exceeds the {MAX_MESSAGE_BYTES}-byte limit")
    try:
        obj = msgpack.unpackb(
            payload,
            object_hook=_decode_hook,
            raw=False,
            strict_map_key=True,
            max_bin_len=MAX_MESSAGE_BYTES,
        )
    except WireError:
        raise
    except Exception as exc:  # msgpack raises several unrelated types for corrupt input
        raise WireError(f"undecodable message: {exc}") from exc
    if not isinstance(obj, dict):
        raise WireError(f"envelope must be a map, got {type(obj).__name__}")
    return obj


def require(envelope: Mapping[str, Any], key: str, kind: type | tuple[type, ...]) -> Any:
    """Fetch ``envelope[key]`` checking its type; raises :class:`WireError` naming the field."""
    if key not in envelope:
        raise WireError(f"envelope lacks field {key!r}")
    value = envelope[key]
    if not isinstance(value, kind):
        raise WireError(f"field {key!r} has type {type(value).__name__}, expected {kind}")
    return value
