"""msgpack framing between a process recorder and its writer process (never pickle).

Items are msgpack arrays (``["m", channel, t_ns, message]``, ``["c", t_ns, id, data, extended, rx]``, ...).
numpy arrays travel as ext type 1: ``dtype.str`` (little-endian, from an allow-list), NUL, the shape as
comma-separated ints, NUL, then the raw bytes; the receiver checks the size before ``frombuffer``.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

EXT_NDARRAY = 1
ALLOWED_DTYPES = frozenset({"|b1", "|i1", "|u1", "<i2", "<u2", "<i4", "<u4", "<i8", "<u8", "<f4", "<f8"})


class PipeCodecError(ValueError):
    """A frame that does not decode to what the sender may send."""


def _default(value: object) -> object:
    if isinstance(value, np.ndarray):
        array = np.ascontiguousarray(value)
        if array.dtype.byteorder == ">":
            array = array.astype(array.dtype.newbyteorder("<"))
        dtype = array.dtype.str
        if dtype not in ALLOWED_DTYPES:
            return array.tolist()  # e.g. object or string arrays: plain lists still travel
        shape = ",".join(str(n) for n in array.shape)
        return msgpack.ExtType(EXT_NDARRAY, f"{dtype}\0{shape}\0".encode() + array.tobytes())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, tuple | set | frozenset):
        return list(value)
    raise TypeError(f"cannot log a value of type {type(value).__name__}")


def pack(item: tuple[Any, ...] | list[Any]) -> bytes:
    """One item as msgpack bytes."""
    packed: bytes = msgpack.packb(item, default=_default, use_bin_type=True)
    return packed


def _ext_hook(code: int, data: bytes) -> object:
    if code != EXT_NDARRAY:
        raise PipeCodecError(f"unknown msgpack ext type {code}")
    try:
        dtype_raw, shape_raw, payload = data.split(b"\0", 2)
        dtype = dtype_raw.decode("ascii")
        shape = tuple(int(n) for n in shape_raw.decode("ascii").split(",") if n)
    except (ValueError, UnicodeDecodeError) as exc:
        raise PipeCodecError(f"malformed array header: {exc}") from None
    if dtype not in ALLOWED_DTYPES:
        raise PipeCodecError(f"array dtype {dtype!r} is not allowed")
    expected = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
    if expected != len(payload):
        raise PipeCodecError(
            f"array of shape {shape} and dtype {dtype} needs {expected} bytes, got {len(payload)}"
        )
    return np.frombuffer(payload, dtype=dtype).reshape(shape)


def unpacker() -> msgpack.Unpacker:
    """A streaming unpacker for the items :func:`pack` writes."""
    return msgpack.Unpacker(raw=False, ext_hook=_ext_hook, max_buffer_size=64 * 1024 * 1024)
