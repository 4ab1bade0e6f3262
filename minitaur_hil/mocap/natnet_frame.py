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


@dataclass(frozen=True, slots=True)
class FrameOfData:
    """A decoded NAT_FRAMEOFDATA. Section tuples other than ``rigid_bodies`` are empty unless decoded with
    ``detail=True``; ``*_count`` always hold the counts found on the wire."""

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
    counts: dict[str, int] = field(default_factory=dict, compare=False)

    @property
    def models_changed(self) -> bool:
        return bool(self.params & FRAME_PARAM_MODELS_CHANGED)


class _Walker:
    """Bounds-checked cursor over one payload; every failure is a :class:`ParseError`."""

    __slots__ = ("buf", "end", "off")

    def __init__(self, buf: bytes) -> None:
        self.buf = buf
        self.off = 0
        self.end = len(buf)

    def i32(self) -> int:
        off = self.off
        if off + 4 > self.end:
            raise ParseError(DropReason.TRUNCATED, f"int32 at {off}")
        self.off = off + 4
        value: int = _I32.unpack_from(self.buf, off)[0]
        return value

    def count(self, min_item: int, what: str) -> int:
        n = self.i32()
        if n < 0:
            raise ParseError(DropReason.NEGATIVE_COUNT, f"{what} count {n}")
        if n * min_item > self.end - self.off:
            raise ParseError(DropReason.ABSURD_COUNT, f"{what} count {n} with {self.end - self.off} B left")
        return n

    def byte_count(self, what: str) -> int:
        n = self.i32()
        if n < 0 or n > self.end - self.off:
            raise ParseError(DropReason.BYTE_COUNT_MISMATCH, f"{what} byte count {n}")
        return n

    def skip(self, n: int) -> None:
        if self.off + n > self.end:
            raise ParseError(DropReason.TRUNCATED, f"skip {n} at {self.off}")
        self.off += n

    def cstr(self) -> str:
        off = self.off
        nul = self.buf.find(b"\0", off, min(self.end, off + MAX_NAME_BYTES + 1))
        if nul < 0:
            raise ParseError(DropReason.BAD_STRING, f"no NUL within {MAX_NAME_BYTES} B at {off}")
        self.off = nul + 1
        return self.buf[off:nul].decode("utf-8", errors="replace")

    def check_section(self, start: int, declared: int, what: str) -> None:
        if self.off - start != declared:
            raise ParseError(
                DropReason.BYTE_COUNT_MISMATCH, f"{what}: byte count {declared}, walked {self.off - start}"
            )


def _rigid_bodies(w: _Walker, n: int) -> tuple[RigidBodyData, ...]:
    size = _RB.size
    if n * size > w.end - w.off:
        raise ParseError(DropReason.TRUNCATED, f"{n} rigid bodies")
    buf, off = w.buf, w.off
    make = RigidBodyData._make
    unpack = _RB.unpack_from
    out = tuple([make(unpack(buf, off + i * size)) for i in range(n)])
    w.off = off + n * size
    return out


def _labeled_markers(w: _Walker, n: int, detail: bool) -> tuple[LabeledMarker, ...]:
    size = _LM.size
    if n * size > w.end - w.off:
        raise ParseError(DropReason.TRUNCATED, f"{n} labeled markers")
    off = w.off
    w.off = off + n * size
    if not detail:
        return ()
    return tuple(LabeledMarker._make(_LM.unpack_from(w.buf, off + i * size)) for i in range(n))


def _points(w: _Walker, n: int, detail: bool) -> tuple[tuple[float, float, float], ...]:
    if n * 12 > w.end - w.off:
        raise ParseError(DropReason.TRUNCATED, f"{n} markers")
    off = w.off
    w.off = off + n * 12
    if not detail:
        return ()
    return tuple(_F32x3.unpack_from(w.buf, off + i * 12) for i in range(n))


def _marker_sets(w: _Walker, n: int, detail: bool) -> tuple[MarkerSet, ...]:
    out = []
    for _ in range(n):
        name = w.cstr()
        markers = _points(w, w.count(12, "marker set markers"), detail)
        if detail:
            out.append(MarkerSet(name, markers))
    return tuple(out)


def _skeletons(w: _Walker, n: int, detail: bool) -> tuple[Skeleton, ...]:
    out = []
    for _ in range(n):
        sid = w.i32()
        bodies = _rigid_bodies(w, w.count(_RB.size, "skeleton bodies"))
        if detail:
            out.append(Skeleton(sid, bodies))
    return tuple(out)


def _assets(w: _Walker, n: int, detail: bool) -> tuple[Asset, ...]:
    out = []
    for _ in range(n):
        aid = w.i32()
        bodies = _rigid_bodies(w, w.count(_RB.size, "asset bodies"))
        markers = _labeled_markers(w, w.count(_LM.size, "asset markers"), detail)
        if detail:
            out.append(Asset(aid, bodies, markers))
    return tuple(out)


def _analog(w: _Walker, n: int, detail: bool) -> tuple[AnalogDevice, ...]:
    out = []
    for _ in range(n):
        did = w.i32()
        n_channels = w.count(4, "analog channels")
        channels = []
        for _ in range(n_channels):
            n_samples = w.count(4, "analog samples")
            off = w.off
            w.skip(4 * n_samples)
            if detail:
                channels.append(struct.unpack_from(f"<{n_samples}f", w.buf, off))
        if detail:
            out.append(AnalogDevice(did, tuple(channels)))
    return tuple(out)


def decode_frame(payload: bytes, layout: FrameLayout, *, detail: bool = False) -> FrameOfData:
    """Decode a NAT_FRAMEOFDATA payload (the ``nDataBytes`` after the 4-byte header).

    :raises ParseError: on any bounds, count, byte-count or length inconsistency.
    """
    w = _Walker(payload)
    v41 = layout is FrameLayout.V41
    counts: dict[str, int] = {}
    frame_number = w.i32()

    def section(name: str, min_item: int) -> tuple[int, int, int]:
        n = w.count(min_item, name)
        declared = w.byte_count(name) if v41 else -1
        counts[name] = n
        return n, declared, w.off

    n, declared, start = section("marker_sets", _MIN_MARKER_SET)
    marker_sets = _marker_sets(w, n, detail)
    if v41:
        w.check_section(start, declared, "marker sets")
    n, declared, start = section("other_markers", 12)
    other = _points(w, n, detail)
    if v41:
        w.check_section(start, declared, "other markers")
    n, declared, start = section("rigid_bodies", _RB.size)
    bodies = _rigid_bodies(w, n)
    if v41:
        w.check_section(start, declared, "rigid bodies")
    n, declared, start = section("skeletons", _MIN_SKELETON)
    skeletons = _skeletons(w, n, detail)
    assets: tuple[Asset, ...] = ()
    if v41:
        w.check_section(start, declared, "skeletons")
        n, declared, start = section("assets", _MIN_ASSET)
        assets = _assets(w, n, detail)
        w.check_section(start, declared, "assets")
    n, declared, start = section("labeled_markers", _LM.size)
    labeled = _labeled_markers(w, n, detail)
    if v41:
        w.check_section(start, declared, "labeled markers")
    n, declared, start = section("force_plates", _MIN_ANALOG)
    plates = _analog(w, n, detail)
    if v41:
        w.check_section(start, declared, "force plates")
    n, declared, start = section("devices", _MIN_ANALOG)
    devices = _analog(w, n, detail)
    if v41:
        w.check_section(start, declared, "devices")

    # The precision stamp is detected by what is left, so 4.1 servers that omit it are accepted too.
    remaining = w.end - w.off
    if remaining == SUFFIX_BYTES_3:
        has_precision = False
    elif remaining == SUFFIX_BYTES_41 and v41:
        has_precision = True
    else:
        raise ParseError(DropReason.LENGTH_MISMATCH, f"{remaining} B left for the frame suffix")
    off = w.off
    timecode, subframe, timestamp, mid, received, transmit = _SUFFIX_HEAD.unpack_from(payload, off)
    off += _SUFFIX_HEAD.size
    precision: tuple[int, int] | None = None
    if has_precision:
        precision = _PRECISION.unpack_from(payload, off)
        off += _PRECISION.size
    params, end_tag = _SUFFIX_TAIL.unpack_from(payload, off)
    return FrameOfData(
        frame_number=frame_number,
        rigid_bodies=bodies,
        timestamp=timestamp,
        stamp_mid_exposure=mid,
        stamp_data_received=received,
        stamp_transmit=transmit,
        params=params,
        timecode=timecode,
        timecode_subframe=subframe,
        precision_timestamp=precision,
        end_tag=end_tag,
        marker_sets=marker_sets,
        other_markers=other,
        skeletons=skeletons,
        assets=assets,
        labeled_markers=labeled,
        force_plates=plates,
        devices=devices,
        counts=counts,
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
