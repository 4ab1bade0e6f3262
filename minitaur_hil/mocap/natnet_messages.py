"""NatNet packet header and the non-frame messages: connect, server info, echo, requests, model definitions.

Layouts from docs/reference/natnet.md §3, §4, §7. Decoders raise :class:`ParseError`; encoders build whole datagrams.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

from minitaur_hil.mocap.drops import DropReason, ParseError

MAX_PACKET_SIZE = 65503
NAME_FIELD_BYTES = 256
SERVER_INFO_BYTES = 279

_HEADER = struct.Struct("<HH")
_I32 = struct.Struct("<i")
_U64 = struct.Struct("<Q")
_ECHO_RESPONSE = struct.Struct("<QQ")
_SERVER_INFO_TAIL = struct.Struct("<4B4BQHB4B")  # 23 bytes after the 256-byte name field
_RB_DESC_HEAD = struct.Struct("<ii3f")
_F32x3 = struct.Struct("<3f")
_F32x4 = struct.Struct("<4f")


class MessageId(IntEnum):
    CONNECT = 0
    SERVER_INFO = 1
    REQUEST = 2
    RESPONSE = 3
    REQUEST_MODELDEF = 4
    MODELDEF = 5
    REQUEST_FRAMEOFDATA = 6
    FRAMEOFDATA = 7
    MESSAGE_STRING = 8
    DISCONNECT = 9
    KEEPALIVE = 10
    DISCONNECT_BY_TIMEOUT = 11
    ECHO_REQUEST = 12
    ECHO_RESPONSE = 13
    DISCOVERY = 14
    UNRECOGNIZED_REQUEST = 100


#: Some sources give NAT_UNRECOGNIZED_REQUEST as 0x100; Motive 2.1 sends 100 (docs/reference/natnet.md §3).
UNRECOGNIZED_REQUEST_ALT = 0x100

Version = tuple[int, int, int, int]


def split_packet(datagram: bytes) -> tuple[int, bytes]:
    """``(message id, payload)`` of one datagram; bytes past ``4 + nDataBytes`` are ignored.

    :raises ParseError: for fewer than 4 bytes or an ``nDataBytes`` beyond the datagram.
    """
    if len(datagram) < 4:
        raise ParseError(DropReason.SHORT_DATAGRAM, f"{len(datagram)} B")
    message_id, n_bytes = _HEADER.unpack_from(datagram, 0)
    if 4 + n_bytes > len(datagram):
        raise ParseError(DropReason.TRUNCATED, f"nDataBytes {n_bytes} in a {len(datagram)} B datagram")
    return message_id, datagram[4 : 4 + n_bytes]


def packet(message_id: int, payload: bytes = b"") -> bytes:
    """A datagram: header + payload."""
    return _HEADER.pack(message_id, len(payload)) + payload


def _name_field(name: str, raw: bytes | None) -> bytes:
    if raw is not None:
        if len(raw) != NAME_FIELD_BYTES:
            raise ValueError(f"raw name field must be {NAME_FIELD_BYTES} bytes")
        return raw
    encoded = name.encode("utf-8")[: NAME_FIELD_BYTES - 1]
    return encoded + b"\0" * (NAME_FIELD_BYTES - len(encoded))


def _name_from_field(field: bytes) -> str:
    # Real Motive leaves garbage after the NUL (docs/reference/natnet.md §4.2): read up to the first NUL only.
    nul = field.find(b"\0")
    return (field if nul < 0 else field[:nul]).decode("utf-8", errors="replace")


@dataclass(frozen=True, slots=True)
class ConnectRequest:
    """NAT_CONNECT / NAT_DISCOVERY payload (any of the §4.1 variants)."""

    name: str = ""
    app_version: Version = (0, 0, 0, 0)
    natnet_version: Version = (0, 0, 0, 0)
    requested_bitstream: Version | None = None
    raw: bytes | None = None  # the payload as received, for exact re-encoding

    @classmethod
    def decode(cls, payload: bytes) -> ConnectRequest:
        """Tolerant: any length is accepted; fields missing from a short payload stay zero."""
        name = _name_from_field(payload[:NAME_FIELD_BYTES])
        app: Version = (0, 0, 0, 0)
        natnet: Version = (0, 0, 0, 0)
        if len(payload) >= NAME_FIELD_BYTES + 8:
            app = tuple(payload[256:260])  # type: ignore[assignment]
            natnet = tuple(payload[260:264])  # type: ignore[assignment]
        requested: Version | None = None
        if len(payload) >= 269:
            requested = tuple(payload[265:269])  # type: ignore[assignment]
        return cls(name, app, natnet, requested, bytes(payload))

    def encode(self, message_id: int = MessageId.CONNECT) -> bytes:
        if self.raw is not None:
            return packet(message_id, self.raw)
        # The SDK-4 form: sender block, subscribedDataOnly = 0, requested bitstream, 4 pad bytes (273 B).
        body = _name_field(self.name, None) + bytes(self.app_version) + bytes(self.natnet_version)
        body += b"\0" + bytes(self.requested_bitstream or (0, 0, 0, 0)) + b"\0" * 4
        return packet(message_id, body)


@dataclass(frozen=True, slots=True)
class ServerInfo:
    """NAT_SERVERINFO (279-byte payload, NatNet >= 3.0)."""

    name: str
    app_version: Version
    natnet_version: Version
    clock_frequency: int
    data_port: int
    multicast: bool
    multicast_group: str
    raw_name_field: bytes | None = None

    @classmethod
    def decode(cls, payload: bytes) -> ServerInfo:
        """:raises ParseError: for a payload shorter than 279 bytes (the NatNet 2.x form is refused)."""
        if len(payload) < SERVER_INFO_BYTES:
            raise ParseError(DropReason.BAD_SERVER_INFO, f"{len(payload)} B < {SERVER_INFO_BYTES}")
        field = bytes(payload[:NAME_FIELD_BYTES])
        t = _SERVER_INFO_TAIL.unpack_from(payload, NAME_FIELD_BYTES)
        return cls(
            name=_name_from_field(field),
            app_version=(t[0], t[1], t[2], t[3]),
            natnet_version=(t[4], t[5], t[6], t[7]),
            clock_frequency=t[8],
            data_port=t[9],
            multicast=bool(t[10]),
            multicast_group=".".join(str(b) for b in t[11:15]),
            raw_name_field=field,
        )

    def encode(self) -> bytes:
        group = [int(p) for p in self.multicast_group.split(".")]
        tail = _SERVER_INFO_TAIL.pack(
            *self.app_version,
            *self.natnet_version,
            self.clock_frequency,
            self.data_port,
            int(self.multicast),
            *group,
        )
        return packet(MessageId.SERVER_INFO, _name_field(self.name, self.raw_name_field) + tail)


def encode_echo_request(client_stamp: int) -> bytes:
    return packet(MessageId.ECHO_REQUEST, _U64.pack(client_stamp))


def decode_echo_request(payload: bytes) -> int:
    if len(payload) < 8:
        raise ParseError(DropReason.TRUNCATED, "echo request")
    stamp: int = _U64.unpack_from(payload, 0)[0]
    return stamp


def encode_echo_response(client_stamp: int, server_ticks: int) -> bytes:
    return packet(MessageId.ECHO_RESPONSE, _ECHO_RESPONSE.pack(client_stamp, server_ticks))


def decode_echo_response(payload: bytes) -> tuple[int, int]:
    """``(echoed client stamp, server ticks at receipt)``."""
    if len(payload) < 16:
        raise ParseError(DropReason.TRUNCATED, "echo response")
    echoed, ticks = _ECHO_RESPONSE.unpack_from(payload, 0)
    return echoed, ticks


def encode_request(command: str) -> bytes:
    """NAT_REQUEST: ASCII command + NUL."""
    return packet(MessageId.REQUEST, command.encode("ascii") + b"\0")


def decode_c_string(payload: bytes) -> str:
    nul = payload.find(b"\0")
    return (payload if nul < 0 else payload[:nul]).decode("utf-8", errors="replace")


# -- model definitions (docs/reference/natnet.md §7) ----------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RigidBodyDescription:
    name: str
    id: int
    parent_id: int = -1
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    marker_positions: tuple[tuple[float, float, float], ...] = ()
    marker_labels: tuple[int, ...] = ()
    marker_names: tuple[str, ...] | None = None  # NatNet >= 4.0
    quat_offset: tuple[float, float, float, float] | None = None  # NatNet >= 4.2


@dataclass(frozen=True, slots=True)
class MarkerSetDescription:
    name: str
    marker_names: tuple[str, ...]


@dataclass(frozen=True, slots=True)
class OtherDescription:
    """A description type this reader does not decode (kept raw; only skippable on 4.1+)."""

    type: int
    raw: bytes


Description = RigidBodyDescription | MarkerSetDescription | OtherDescription


@dataclass(frozen=True, slots=True)
class ModelDefinitions:
    descriptions: tuple[Description, ...]
    #: True when an unknown type on a pre-4.1 server (no size field) ended the walk early.
    incomplete: bool = False

    def rigid_body_names(self) -> dict[int, str]:
        return {d.id: d.name for d in self.descriptions if isinstance(d, RigidBodyDescription)}


class _Cursor:
    __slots__ = ("buf", "off")

    def __init__(self, buf: bytes, off: int = 0) -> None:
        self.buf = buf
        self.off = off

    def take(self, st: struct.Struct) -> tuple[Any, ...]:
        if self.off + st.size > len(self.buf):
            raise ParseError(DropReason.TRUNCATED, f"model definitions at {self.off}")
        out = st.unpack_from(self.buf, self.off)
        self.off += st.size
        return out

    def i32(self) -> int:
        value: int = self.take(_I32)[0]
        return value

    def count(self, min_item: int) -> int:
        n = self.i32()
        if n < 0:
            raise ParseError(DropReason.NEGATIVE_COUNT, f"model definition count {n}")
        if n * min_item > len(self.buf) - self.off:
            raise ParseError(DropReason.ABSURD_COUNT, f"model definition count {n}")
        return n

    def cstr(self) -> str:
        nul = self.buf.find(b"\0", self.off, self.off + NAME_FIELD_BYTES + 1)
        if nul < 0:
            raise ParseError(DropReason.BAD_STRING, f"model definitions at {self.off}")
        text = self.buf[self.off : nul].decode("utf-8", errors="replace")
        self.off = nul + 1
        return text


def _floats(values: tuple[Any, ...]) -> tuple[float, float, float]:
    x, y, z = values
    return (float(x), float(y), float(z))


def _decode_rigid_body(c: _Cursor, version: tuple[int, int]) -> RigidBodyDescription:
    name = c.cstr()
    rid, parent, ox, oy, oz = c.take(_RB_DESC_HEAD)
    quat_offset = None
    if version >= (4, 2):
        qx, qy, qz, qw = c.take(_F32x4)
        quat_offset = (float(qx), float(qy), float(qz), float(qw))
    n = c.count(16)
    positions = tuple(_floats(c.take(_F32x3)) for _ in range(n))
    labels = tuple(c.i32() for _ in range(n))
    names = tuple(c.cstr() for _ in range(n)) if version >= (4, 0) else None
    return RigidBodyDescription(
        name, int(rid), int(parent), (float(ox), float(oy), float(oz)), positions, labels, names, quat_offset
    )


def decode_modeldef(payload: bytes, version: tuple[int, int]) -> ModelDefinitions:
    """Decode NAT_MODELDEF for a server speaking NatNet ``version`` (major, minor).

    :raises ParseError: on any bounds inconsistency, or when the walk does not consume the payload.
    """
    c = _Cursor(bytes(payload))
    sized = version >= (4, 1)
    n = c.count(8)
    out: list[Description] = []
    for _ in range(n):
        kind = c.i32()
        size = c.i32() if sized else -1
        if sized and (size < 0 or size > len(c.buf) - c.off):
            raise ParseError(DropReason.BYTE_COUNT_MISMATCH, f"description size {size}")
        start = c.off
        if kind == 0:
            name = c.cstr()
            out.append(MarkerSetDescription(name, tuple(c.cstr() for _ in range(c.count(1)))))
        elif kind == 1:
            out.append(_decode_rigid_body(c, version))
        elif sized:
            out.append(OtherDescription(kind, c.buf[start : start + size]))
            c.off = start + size
        else:
            # Pre-4.1 descriptions carry no size, so an unknown type ends the walk (names so far are kept).
            return ModelDefinitions(tuple(out), incomplete=True)
        if sized and c.off - start != size:
            raise ParseError(
                DropReason.BYTE_COUNT_MISMATCH, f"description size {size}, walked {c.off - start}"
            )
    if c.off != len(c.buf):
        raise ParseError(DropReason.LENGTH_MISMATCH, f"model definitions: {len(c.buf) - c.off} B left")
    return ModelDefinitions(tuple(out))


def _cstr(text: str) -> bytes:
    return text.encode("utf-8") + b"\0"


def _encode_description(d: Description, version: tuple[int, int]) -> tuple[int, bytes]:
    if isinstance(d, MarkerSetDescription):
        body = _cstr(d.name) + _I32.pack(len(d.marker_names)) + b"".join(_cstr(m) for m in d.marker_names)
        return 0, body
    if isinstance(d, RigidBodyDescription):
        parts = [_cstr(d.name), _RB_DESC_HEAD.pack(d.id, d.parent_id, *d.offset)]
        if version >= (4, 2):
            parts.append(_F32x4.pack(*(d.quat_offset or (0.0, 0.0, 0.0, 1.0))))
        parts.append(_I32.pack(len(d.marker_positions)))
        parts += [_F32x3.pack(*p) for p in d.marker_positions]
        labels = d.marker_labels or (0,) * len(d.marker_positions)
        parts += [_I32.pack(label) for label in labels]
        if version >= (4, 0):
            names = d.marker_names or tuple(f"Marker{i + 1}" for i in range(len(d.marker_positions)))
            parts += [_cstr(m) for m in names]
        return 1, b"".join(parts)
    return d.type, d.raw


def encode_modeldef(defs: ModelDefinitions, version: tuple[int, int]) -> bytes:
    """The whole NAT_MODELDEF datagram for a server speaking NatNet ``version``."""
    sized = version >= (4, 1)
    parts = [_I32.pack(len(defs.descriptions))]
    for d in defs.descriptions:
        kind, body = _encode_description(d, version)
        if isinstance(d, OtherDescription) and not sized:
            raise ValueError("unknown description types cannot be encoded before NatNet 4.1")
        parts.append(_I32.pack(kind))
        if sized:
            parts.append(_I32.pack(len(body)))
        parts.append(body)
    return packet(MessageId.MODELDEF, b"".join(parts))
