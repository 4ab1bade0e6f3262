"""The wire format between jobs: msgpack envelopes with raw little-endian array bytes. Never pickle.

Arrays travel as :mod:`minitaur_hil.msgpack_arrays` encodes them (``{"__nd__": True, "dtype": "<f4", "shape":
[T, 112], "data": <bytes>}``, rebuilt only after the dtype, shape and byte count are checked). This module
adds the envelope: a map, at most :data:`MAX_MESSAGE_BYTES`, and every failure as :class:`WireError`, so a
malformed or hostile message raises instead of executing anything or allocating without bound.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from minitaur_hil.msgpack_arrays import ALLOWED_DTYPES, MAX_ARRAY_DIMS, ArrayCodecError, packb, unpackb

__all__ = [
    "ALLOWED_DTYPES",
    "MAX_ARRAY_DIMS",
    "MAX_MESSAGE_BYTES",
    "PROTOCOL_VERSION",
    "WireError",
    "pack",
    "require",
    "unpack",
]

PROTOCOL_VERSION = 1
MAX_MESSAGE_BYTES = 256 * 1024 * 1024


class WireError(ValueError):
    """A message that does not decode to a well-formed envelope."""


def pack(message: Mapping[str, Any]) -> bytes:
    """Serialise an envelope (a dict of plain values and numpy arrays)."""
    try:
        return packb(dict(message))
    except (ArrayCodecError, TypeError) as exc:
        raise WireError(f"cannot cross the wire: {exc}") from exc


def unpack(payload: bytes) -> dict[str, Any]:
    """Deserialise an envelope; raises :class:`WireError` on anything malformed."""
    if len(payload) > MAX_MESSAGE_BYTES:
        raise WireError(f"message of {len(payload)} bytes exceeds the {MAX_MESSAGE_BYTES}-byte limit")
    try:
        obj = unpackb(payload, max_bytes=MAX_MESSAGE_BYTES)
    except ArrayCodecError as exc:
        raise WireError(str(exc)) from exc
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
