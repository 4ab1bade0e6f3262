"""JSON encoding of log messages: numpy values, non-finite floats, CAN payloads.

Encoding runs in the recorder's writer thread, never on the control thread. The fast path is one C-level
``json.dumps`` call; only a message that holds NaN or infinity takes the slow path that rewrites those
values as ``null`` (JSON cannot carry them, and Foxglove's parser rejects the ``NaN`` token).
"""

from __future__ import annotations

import base64
import json
import math
from typing import Any

import numpy as np

from minitaur_hil.logs.channels import timestamp


def _default(value: object) -> object:
    """Turn numpy arrays and scalars (and bytes) into JSON-native values."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, bytes | bytearray | memoryview):
        return base64.b64encode(bytes(value)).decode("ascii")
    if isinstance(value, tuple | set | frozenset):
        return list(value)
    raise TypeError(f"cannot log a value of type {type(value).__name__}")


def finite_only(value: Any) -> Any:
    """A copy of ``value`` with every non-finite float replaced by None (after numpy conversion): strict JSON
    has no NaN, and a missing number is what a NaN means here. Also the `evaluate --json` output's rule."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: finite_only(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [finite_only(item) for item in value]
    if isinstance(value, np.ndarray | np.generic):
        return finite_only(_default(value))
    return value


def encode_message(message: dict[str, Any], t_ns: int) -> bytes:
    """Encode one message as compact UTF-8 JSON, adding ``timestamp`` from ``t_ns`` when it has none (and to
    each entity of a scene update and each frame transform: Foxglove's SceneUpdate and FrameTransforms carry
    their times there). The caller's message is not changed."""
    if "timestamp" not in message:
        message = {"timestamp": timestamp(t_ns), **message}
    for key in ("entities", "transforms"):
        if key in message:
            stamp = timestamp(t_ns)
            items = [e if "timestamp" in e else {"timestamp": stamp, **e} for e in message[key]]
            message = {**message, key: items}
    try:
        text = json.dumps(message, separators=(",", ":"), allow_nan=False, default=_default)
    except ValueError:  # a NaN or infinity somewhere: rare, so the slow walk is fine
        text = json.dumps(finite_only(message), separators=(",", ":"), allow_nan=False, default=_default)
    return text.encode()


def can_frame_message(t_ns: int, arbitration_id: int, data: bytes, is_extended: bool, is_rx: bool) -> bytes:
    """Encode one raw CAN frame for the ``/can`` channel.

    Frames are most of the log's messages (16 per bus cycle), so this builds the fixed JSON layout directly
    (every value is an int, a bool or a base64/hex string: nothing to escape) at a fraction of
    ``json.dumps``'s cost, all of it time the writer thread holds the GIL.
    """
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return (
        f'{{"timestamp":{{"sec":{sec},"nsec":{nsec}}},"id":{int(arbitration_id)},'
        f'"extended":{"true" if is_extended else "false"},"rx":{"true" if is_rx else "false"},'
        f'"dlc":{len(data)},"data":"{base64.b64encode(data).decode("ascii")}","hex":"{data.hex()}"}}'
    ).encode()


def decode_message(data: bytes) -> dict[str, Any]:
    """Decode one JSON message; ``ValueError`` for bad JSON, ``TypeError`` for JSON that is not an object."""
    value = json.loads(data)
    if not isinstance(value, dict):
        raise TypeError(f"a log message must be a JSON object, got {type(value).__name__}")
    return value


def can_frame_payload(message: dict[str, Any]) -> bytes:
    """The payload bytes of a decoded ``/can`` message."""
    return base64.b64decode(message["data"], validate=True)
