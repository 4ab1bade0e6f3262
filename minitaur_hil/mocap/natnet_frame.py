"""NAT_FRAMEOFDATA codec for the NatNet 3.0/3.1/4.0 layout and the 4.1+ layout (natnet.md §5).

Decoding walks every section (the suffix sits behind them) and applies the consistency gate: the walk
must consume exactly the payload, and on 4.1+ every section's byte count must equal the bytes walked.
``detail=False`` (the reader's hot path) walks marker, skeleton, asset and analog sections without
building objects for them; ``detail=True`` keeps everything so that :func:`encode_frame` reproduces the
datagram byte for byte.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from enum import Enum
from typing import NamedTuple

from minitaur_hil.mocap.drops import DropReason, ParseError

NAT_FRAMEOFDATA = 7
MAX_NAME_BYTES = 256

_HEADER = struct.Struct("<HH")
_I32 = struct.Struct("<i")
_I32x2 = struct.Struct("<ii")
_F32 = struct.Struct("<f")
_F32x3 = struct.Struct("<3f")
_RB = struct.Struct("<i3f4ffh")  # 38 bytes
_LM = struct.Struct("<i3ffhf")  # 26 bytes
_SUFFIX_HEAD = struct.Struct("<IIdQQQ")  # timecode, subframe, timestamp, 3 host tick stamps: 40 bytes
_PRECISION = struct.Struct("<II")
_SUFFIX_TAIL = struct.Struct("<hi")  # frame params, end-of-data tag

SUFFIX_BYTES_3 = _SUFFIX_HEAD.size + _SUFFIX_TAIL.size  # 46
SUFFIX_BYTES_41 = SUFFIX_BYTES_3 + _PRECISION.size  # 54

# Minimal item sizes for "count x size <= remaining" checks before any loop (natnet.md §5).
_MIN_MARKER_SET = 5
_MIN_SKELETON = 8
_MIN_ASSET = 12
_MIN_ANALOG = 8

#: Section names, in wire order, for :attr:`FrameOfData.counts` (assets are always 0 before 4.1).
SECTIONS = (
    "marker_sets",
    "other_markers",
    "rigid_bodies",
    "skeletons",
    "assets",
    "labeled_markers",
    "force_plates",
    "devices",
)

FRAME_PARAM_RECORDING = 0x01
FRAME_PARAM_MODELS_CHANGED = 0x02
RB_PARAM_TRACKED = 0x01


class FrameLayout(Enum):
    """The two NAT_FRAMEOFDATA layouts: 3.0 == 3.1 == 4.0, and 4.1+ (byte counts, assets, precision)."""

    V3 = "3"
    V41 = "4.1"

    @property
    def other(self) -> FrameLayout:
        return FrameLayout.V41 if self is FrameLayout.V3 else FrameLayout.V3


def layout_for_version(major: int, minor: int) -> FrameLayout:
    """The frame layout a server speaking NatNet ``major.minor`` uses (3.0–4.0 vs 4.1+)."""
    return FrameLayout.V41 if (major, minor) >= (4, 1) else FrameLayout.V3


class RigidBodyData(NamedTuple):
    """One rigid body as on the wire (Motive's frame, usually Y-up); ``params`` bit 0 = tracking valid."""

    id: int
    x: float
    y: float
    z: float
    qx: float
    qy: float
    qz: float
    qw: float
    mean_error: float
    params: int

    @property
    def tracked(self) -> bool:
        return bool(self.params & RB_PARAM_TRACKED)


class LabeledMarker(NamedTuple):
    """A labeled (or asset) marker: id = model << 16 | marker; ``params`` bit 0 = occluded."""

    id: int
    x: float
    y: float
    z: float
    size: float
    params: int
    residual: float


@dataclass(frozen=True, slots=True)
class MarkerSet:
    name: str
    markers: tuple[tuple[float, float, float], ...]


@dataclass(frozen=True, slots=True)
class Skeleton:
    id: int
    bodies: tuple[RigidBodyData, ...]


@dataclass(frozen=True, slots=True)
class Asset:
    id: int
    bodies: tuple[RigidBodyData, ...]
    markers: tuple[LabeledMarker, ...]


@dataclass(frozen=True, slots=True)
class AnalogDevice:
    """A force plate or a device: per channel, the analog samples of this mocap frame."""

    id: int
    channels: tuple[tuple[float, ...], ...]


@dataclass(slots=True)
class FrameOfData:
    """A decoded NAT_FRAMEOFDATA. Section tuples other than ``rigid_bodies`` are empty unless decoded with
    ``detail=True``; ``counts`` always holds the item counts found on the wire, in :data:`SECTIONS` order.

    Not frozen: a frozen dataclass pays an ``object.__setattr__`` per field, and this is built per datagram.
    Treat it as read-only."""

    frame_number: int
    rigid_bodies: tuple[RigidBodyData, ...]
    timestamp: float
    stamp_mid_exposure: int
    stamp_data_received: int
    stamp_transmit: int
    params: int = 0
    timecode: int = 0
    timecode_subframe: int = 0
    precision_timestamp: tuple[int, int] | None = None
    end_tag: int = 0
    marker_sets: tuple[MarkerSet, ...] = ()
    other_markers: tuple[tuple[float, float, float], ...] = ()
    skeletons: tuple[Skeleton, ...] = ()
    assets: tuple[Asset, ...] = ()
    labeled_markers: tuple[LabeledMarker, ...] = ()
    force_plates: tuple[AnalogDevice, ...] = ()
    devices: tuple[AnalogDevice, ...] = ()
    counts: tuple[int, ...] = field(default=(), compare=False)

    @property
    def models_changed(self) -> bool:
        return bool(self.params & FRAME_PARAM_MODELS_CHANGED)


# The decoder is written as flat functions over (buf, off, end) with local variables: it runs for every
# datagram at 120-240 Hz, and attribute access on a cursor object costs more than the struct calls.
_unpack_i32 = _I32.unpack_from
_unpack_rb = _RB.unpack_from
_RB_SIZE = _RB.size
_LM_SIZE = _LM.size


def _i32(buf: bytes, off: int, end: int) -> int:
    if off + 4 > end:
        raise ParseError(DropReason.TRUNCATED, f"int32 at {off}")
    value: int = _unpack_i32(buf, off)[0]
    return value


def _count(buf: bytes, off: int, end: int, min_item: int, what: str) -> int:
    """The int32 count at ``off``, checked: not negative, and count x min_item fits in what is left."""
    n = _i32(buf, off, end)
    if n < 0:
        raise ParseError(DropReason.NEGATIVE_COUNT, f"{what} count {n}")
    if n * min_item > end - off - 4:
        raise ParseError(DropReason.ABSURD_COUNT, f"{what} count {n} with {end - off - 4} B left")
    return n


def _byte_count(buf: bytes, off: int, end: int, what: str) -> int:
    n = _i32(buf, off, end)
    if n < 0 or n > end - off - 4:
        raise ParseError(DropReason.BYTE_COUNT_MISMATCH, f"{what} byte count {n}")
    return n


def _cstr(buf: bytes, off: int, end: int) -> tuple[str, int]:
    nul = buf.find(b"\0", off, min(end, off + MAX_NAME_BYTES + 1))
    if nul < 0:
        raise ParseError(DropReason.BAD_STRING, f"no NUL within {MAX_NAME_BYTES} B at {off}")
    return buf[off:nul].decode("utf-8", errors="replace"), nul + 1


def _rigid_bodies(buf: bytes, off: int, end: int, n: int) -> tuple[tuple[RigidBodyData, ...], int]:
    stop = off + n * _RB_SIZE
    if stop > end:
        raise ParseError(DropReason.TRUNCATED, f"{n} rigid bodies")
    make = RigidBodyData._make
    return tuple([make(_unpack_rb(buf, o)) for o in range(off, stop, _RB_SIZE)]), stop


def _labeled_markers(
    buf: bytes, off: int, end: int, n: int, detail: bool
) -> tuple[tuple[LabeledMarker, ...], int]:
    stop = off + n * _LM_SIZE
    if stop > end:
        raise ParseError(DropReason.TRUNCATED, f"{n} labeled markers")
    if not detail:
        return (), stop
    return tuple(LabeledMarker._make(_LM.unpack_from(buf, o)) for o in range(off, stop, _LM_SIZE)), stop


def _points(
    buf: bytes, off: int, end: int, n: int, detail: bool
) -> tuple[tuple[tuple[float, float, float], ...], int]:
    stop = off + n * 12
    if stop > end:
        raise ParseError(DropReason.TRUNCATED, f"{n} markers")
    if not detail:
        return (), stop
    return tuple(_F32x3.unpack_from(buf, o) for o in range(off, stop, 12)), stop


def _marker_sets(buf: bytes, off: int, end: int, n: int, detail: bool) -> tuple[tuple[MarkerSet, ...], int]:
    out = []
    for _ in range(n):
        name, off = _cstr(buf, off, end)
        m = _count(buf, off, end, 12, "marker set markers")
        markers, off = _points(buf, off + 4, end, m, detail)
        if detail:
            out.append(MarkerSet(name, markers))
    return tuple(out), off


def _skeletons(buf: bytes, off: int, end: int, n: int, detail: bool) -> tuple[tuple[Skeleton, ...], int]:
    out = []
    for _ in range(n):
        sid = _i32(buf, off, end)
        k = _count(buf, off + 4, end, _RB_SIZE, "skeleton bodies")
        bodies, off = _rigid_bodies(buf, off + 8, end, k)
        if detail:
            out.append(Skeleton(sid, bodies))
    return tuple(out), off


def _assets(buf: bytes, off: int, end: int, n: int, detail: bool) -> tuple[tuple[Asset, ...], int]:
    out = []
    for _ in range(n):
        aid = _i32(buf, off, end)
        k = _count(buf, off + 4, end, _RB_SIZE, "asset bodies")
        bodies, off = _rigid_bodies(buf, off + 8, end, k)
        m = _count(buf, off, end, _LM_SIZE, "asset markers")
        markers, off = _labeled_markers(buf, off + 4, end, m, detail)
        if detail:
            out.append(Asset(aid, bodies, markers))
    return tuple(out), off


def _analog(buf: bytes, off: int, end: int, n: int, detail: bool) -> tuple[tuple[AnalogDevice, ...], int]:
    out = []
    for _ in range(n):
        did = _i32(buf, off, end)
        n_channels = _count(buf, off + 4, end, 4, "analog channels")
        off += 8
        channels = []
        for _ in range(n_channels):
            n_samples = _count(buf, off, end, 4, "analog samples")
            off += 4
            if detail:
                channels.append(struct.unpack_from(f"<{n_samples}f", buf, off))
            off += 4 * n_samples
        if detail:
            out.append(AnalogDevice(did, tuple(channels)))
    return tuple(out), off


def _check_section(start: int, off: int, declared: int, what: str) -> None:
    if off - start != declared:
        raise ParseError(
            DropReason.BYTE_COUNT_MISMATCH, f"{what}: byte count {declared}, walked {off - start}"
        )


def decode_frame(payload: bytes, layout: FrameLayout, *, detail: bool = False) -> FrameOfData:
    """Decode a NAT_FRAMEOFDATA payload (the ``nDataBytes`` after the 4-byte header).

    :raises ParseError: on any bounds, count, byte-count or length inconsistency.
    """
    buf = payload if isinstance(payload, bytes) else bytes(payload)
    end = len(buf)
    v41 = layout is FrameLayout.V41
    head = 8 if v41 else 4  # a section starts with its count, and on 4.1+ a byte count after it
    frame_number = _i32(buf, 0, end)
    off = 4

    n_sets = _count(buf, off, end, _MIN_MARKER_SET, "marker sets")
    declared = _byte_count(buf, off + 4, end, "marker sets") if v41 else 0
    start = off = off + head
    marker_sets, off = _marker_sets(buf, off, end, n_sets, detail)
    if v41:
        _check_section(start, off, declared, "marker sets")

    n_other = _count(buf, off, end, 12, "other markers")
    declared = _byte_count(buf, off + 4, end, "other markers") if v41 else 0
    start = off = off + head
    other, off = _points(buf, off, end, n_other, detail)
    if v41:
        _check_section(start, off, declared, "other markers")

    n_bodies = _count(buf, off, end, _RB_SIZE, "rigid bodies")
    declared = _byte_count(buf, off + 4, end, "rigid bodies") if v41 else 0
    start = off = off + head
    bodies, off = _rigid_bodies(buf, off, end, n_bodies)
    if v41:
        _check_section(start, off, declared, "rigid bodies")

    n_skeletons = _count(buf, off, end, _MIN_SKELETON, "skeletons")
    declared = _byte_count(buf, off + 4, end, "skeletons") if v41 else 0
    start = off = off + head
    skeletons, off = _skeletons(buf, off, end, n_skeletons, detail)
    assets: tuple[Asset, ...] = ()
    n_assets = 0
    if v41:
        _check_section(start, off, declared, "skeletons")
        n_assets = _count(buf, off, end, _MIN_ASSET, "assets")
        declared = _byte_count(buf, off + 4, end, "assets")
        start = off = off + head
        assets, off = _assets(buf, off, end, n_assets, detail)
        _check_section(start, off, declared, "assets")

    n_labeled = _count(buf, off, end, _LM_SIZE, "labeled markers")
    declared = _byte_count(buf, off + 4, end, "labeled markers") if v41 else 0
    start = off = off + head
    labeled, off = _labeled_markers(buf, off, end, n_labeled, detail)
    if v41:
        _check_section(start, off, declared, "labeled markers")

    n_plates = _count(buf, off, end, _MIN_ANALOG, "force plates")
    declared = _byte_count(buf, off + 4, end, "force plates") if v41 else 0
    start = off = off + head
    plates, off = _analog(buf, off, end, n_plates, detail)
    if v41:
        _check_section(start, off, declared, "force plates")

    n_devices = _count(buf, off, end, _MIN_ANALOG, "devices")
    declared = _byte_count(buf, off + 4, end, "devices") if v41 else 0
    start = off = off + head
    devices, off = _analog(buf, off, end, n_devices, detail)
    if v41:
        _check_section(start, off, declared, "devices")

    # The precision stamp is detected by what is left, so 4.1 servers that omit it are accepted too.
    remaining = end - off
    if remaining == SUFFIX_BYTES_3:
        precision: tuple[int, int] | None = None
        timecode, subframe, timestamp, mid, received, transmit = _SUFFIX_HEAD.unpack_from(buf, off)
        params, end_tag = _SUFFIX_TAIL.unpack_from(buf, off + _SUFFIX_HEAD.size)
    elif remaining == SUFFIX_BYTES_41 and v41:
        timecode, subframe, timestamp, mid, received, transmit = _SUFFIX_HEAD.unpack_from(buf, off)
        precision = _PRECISION.unpack_from(buf, off + _SUFFIX_HEAD.size)
        params, end_tag = _SUFFIX_TAIL.unpack_from(buf, off + _SUFFIX_HEAD.size + _PRECISION.size)
    else:
        raise ParseError(DropReason.LENGTH_MISMATCH, f"{remaining} B left for the frame suffix")
    return FrameOfData(
        frame_number,
        bodies,
        timestamp,
        mid,
        received,
        transmit,
        params,
        timecode,
        subframe,
        precision,
        end_tag,
        marker_sets,
        other,
        skeletons,
        assets,
        labeled,
        plates,
        devices,
        (n_sets, n_other, n_bodies, n_skeletons, n_assets, n_labeled, n_plates, n_devices),
    )


def _enc_bodies(bodies: tuple[RigidBodyData, ...]) -> bytes:
    return b"".join(_RB.pack(*b) for b in bodies)


def _enc_markers(markers: tuple[LabeledMarker, ...]) -> bytes:
    return b"".join(_LM.pack(*m) for m in markers)


def _enc_points(points: tuple[tuple[float, float, float], ...]) -> bytes:
    return b"".join(_F32x3.pack(*p) for p in points)


def _enc_cstr(text: str) -> bytes:
    raw = text.encode("utf-8")
    if len(raw) > MAX_NAME_BYTES or b"\0" in raw:
        raise ValueError(f"name must be at most {MAX_NAME_BYTES} bytes without NUL: {text!r}")
    return raw + b"\0"


def _enc_analog(items: tuple[AnalogDevice, ...]) -> bytes:
    parts = []
    for item in items:
        parts.append(_I32x2.pack(item.id, len(item.channels)))
        for channel in item.channels:
            parts.append(_I32.pack(len(channel)) + struct.pack(f"<{len(channel)}f", *channel))
    return b"".join(parts)


def encode_frame(frame: FrameOfData, layout: FrameLayout) -> bytes:
    """The whole NAT_FRAMEOFDATA datagram (header included) for ``frame`` in ``layout``.

    The 4.1 precision stamp is written when ``frame.precision_timestamp`` is not None (4.1 layout only).
    """
    v41 = layout is FrameLayout.V41
    sections: list[tuple[int, bytes]] = [
        (
            len(frame.marker_sets),
            b"".join(
                _enc_cstr(s.name) + _I32.pack(len(s.markers)) + _enc_points(s.markers)
                for s in frame.marker_sets
            ),
        ),
        (len(frame.other_markers), _enc_points(frame.other_markers)),
        (len(frame.rigid_bodies), _enc_bodies(frame.rigid_bodies)),
        (
            len(frame.skeletons),
            b"".join(_I32x2.pack(s.id, len(s.bodies)) + _enc_bodies(s.bodies) for s in frame.skeletons),
        ),
    ]
    if v41:
        sections.append(
            (
                len(frame.assets),
                b"".join(
                    _I32x2.pack(a.id, len(a.bodies))
                    + _enc_bodies(a.bodies)
                    + _I32.pack(len(a.markers))
                    + _enc_markers(a.markers)
                    for a in frame.assets
                ),
            )
        )
    sections += [
        (len(frame.labeled_markers), _enc_markers(frame.labeled_markers)),
        (len(frame.force_plates), _enc_analog(frame.force_plates)),
        (len(frame.devices), _enc_analog(frame.devices)),
    ]
    parts = [_I32.pack(frame.frame_number)]
    for n, body in sections:
        parts.append(_I32x2.pack(n, len(body)) if v41 else _I32.pack(n))
        parts.append(body)
    parts.append(
        _SUFFIX_HEAD.pack(
            frame.timecode,
            frame.timecode_subframe,
            frame.timestamp,
            frame.stamp_mid_exposure,
            frame.stamp_data_received,
            frame.stamp_transmit,
        )
    )
    if v41 and frame.precision_timestamp is not None:
        parts.append(_PRECISION.pack(*frame.precision_timestamp))
    parts.append(_SUFFIX_TAIL.pack(frame.params, frame.end_tag))
    payload = b"".join(parts)
    return _HEADER.pack(NAT_FRAMEOFDATA, len(payload)) + payload
