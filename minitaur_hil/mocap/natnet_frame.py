"""NAT_FRAMEOFDATA codec for the NatNet 3.0/3.1/4.0 layout and the 4.1+ layout (docs/reference/natnet.md §5).

Decoding walks every section (the suffix sits behind them) and applies the consistency gate: the walk
must consume exactly the payload, and on 4.1+ every section's byte count must equal the bytes walked.
``detail=False`` (the reader's hot path) walks marker, skeleton, asset and analog sections without
building objects for them; ``detail=True`` keeps everything so that :func:`encode_frame` reproduces the
datagram byte for byte.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any

from minitaur_hil.mocap.drops import DropReason, ParseError
from minitaur_hil.mocap.natnet_frame_types import (
    FRAME_PARAM_MODELS_CHANGED,
    FRAME_PARAM_RECORDING,
    HEADER,
    I32,
    LM,
    MAX_NAME_BYTES,
    MIN_ANALOG,
    MIN_ASSET,
    MIN_MARKER_SET,
    MIN_SKELETON,
    NAT_FRAMEOFDATA,
    PRECISION,
    RB,
    RB_PARAM_TRACKED,
    SECTIONS,
    SUFFIX_BYTES_3,
    SUFFIX_BYTES_41,
    SUFFIX_HEAD,
    SUFFIX_TAIL,
    AnalogDevice,
    Asset,
    F32x3,
    FrameLayout,
    FrameOfData,
    I32x2,
    LabeledMarker,
    MarkerSet,
    RigidBodyData,
    Skeleton,
    layout_for_version,
)

__all__ = [
    "FRAME_PARAM_MODELS_CHANGED",
    "FRAME_PARAM_RECORDING",
    "MAX_NAME_BYTES",
    "NAT_FRAMEOFDATA",
    "RB_PARAM_TRACKED",
    "SECTIONS",
    "SUFFIX_BYTES_3",
    "SUFFIX_BYTES_41",
    "AnalogDevice",
    "Asset",
    "FrameLayout",
    "FrameOfData",
    "LabeledMarker",
    "MarkerSet",
    "RigidBodyData",
    "Skeleton",
    "decode_frame",
    "encode_frame",
    "layout_for_version",
]

# The decoder is written as flat functions over (buf, off, end) with local variables: it runs for every
# datagram at 120-240 Hz, and attribute access on a cursor object costs more than the struct calls.
_unpack_i32 = I32.unpack_from
_unpack_rb = RB.unpack_from
_RB_SIZE = RB.size
_LM_SIZE = LM.size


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


def _rigid_bodies(
    buf: bytes, off: int, end: int, n: int, detail: bool = True
) -> tuple[tuple[RigidBodyData, ...], int]:
    """The rigid bodies, whatever ``detail`` says: they are the poses every caller wants."""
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
    return tuple(LabeledMarker._make(LM.unpack_from(buf, o)) for o in range(off, stop, _LM_SIZE)), stop


def _points(
    buf: bytes, off: int, end: int, n: int, detail: bool
) -> tuple[tuple[tuple[float, float, float], ...], int]:
    stop = off + n * 12
    if stop > end:
        raise ParseError(DropReason.TRUNCATED, f"{n} markers")
    if not detail:
        return (), stop
    return tuple(F32x3.unpack_from(buf, o) for o in range(off, stop, 12)), stop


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


# The frame's sections in wire order: name, least bytes per item (bounds the count), reader, 4.1+ only. On 4.1+
# each starts with its count and a byte count that must match what was walked; before 4.1 with the count only.
_SECTIONS: tuple[
    tuple[str, int, Callable[[bytes, int, int, int, bool], tuple[tuple[Any, ...], int]], bool], ...
] = (
    ("marker sets", MIN_MARKER_SET, _marker_sets, False),
    ("other markers", 12, _points, False),
    ("rigid bodies", _RB_SIZE, _rigid_bodies, False),
    ("skeletons", MIN_SKELETON, _skeletons, False),
    ("assets", MIN_ASSET, _assets, True),
    ("labeled markers", _LM_SIZE, _labeled_markers, False),
    ("force plates", MIN_ANALOG, _analog, False),
    ("devices", MIN_ANALOG, _analog, False),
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

    sections: list[tuple[Any, ...]] = []
    counts: list[int] = []
    for what, min_item, read, v41_only in _SECTIONS:
        if v41_only and not v41:
            sections.append(())
            counts.append(0)
            continue
        n = _count(buf, off, end, min_item, what)
        declared = _byte_count(buf, off + 4, end, what) if v41 else 0
        start = off = off + head
        items, off = read(buf, off, end, n, detail)
        if v41:
            _check_section(start, off, declared, what)
        sections.append(items)
        counts.append(n)
    marker_sets, other, bodies, skeletons, assets, labeled, plates, devices = sections

    # The precision stamp is detected by what is left, so 4.1 servers that omit it are accepted too.
    remaining = end - off
    if remaining == SUFFIX_BYTES_3:
        precision: tuple[int, int] | None = None
        timecode, subframe, timestamp, mid, received, transmit = SUFFIX_HEAD.unpack_from(buf, off)
        params, end_tag = SUFFIX_TAIL.unpack_from(buf, off + SUFFIX_HEAD.size)
    elif remaining == SUFFIX_BYTES_41 and v41:
        timecode, subframe, timestamp, mid, received, transmit = SUFFIX_HEAD.unpack_from(buf, off)
        precision = PRECISION.unpack_from(buf, off + SUFFIX_HEAD.size)
        params, end_tag = SUFFIX_TAIL.unpack_from(buf, off + SUFFIX_HEAD.size + PRECISION.size)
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
        tuple(counts),
    )


def _enc_bodies(bodies: tuple[RigidBodyData, ...]) -> bytes:
    return b"".join(RB.pack(*b) for b in bodies)


def _enc_markers(markers: tuple[LabeledMarker, ...]) -> bytes:
    return b"".join(LM.pack(*m) for m in markers)


def _enc_points(points: tuple[tuple[float, float, float], ...]) -> bytes:
    return b"".join(F32x3.pack(*p) for p in points)


def _enc_cstr(text: str) -> bytes:
    raw = text.encode("utf-8")
    if len(raw) > MAX_NAME_BYTES or b"\0" in raw:
        raise ValueError(f"name must be at most {MAX_NAME_BYTES} bytes without NUL: {text!r}")
    return raw + b"\0"


def _enc_analog(items: tuple[AnalogDevice, ...]) -> bytes:
    parts = []
    for item in items:
        parts.append(I32x2.pack(item.id, len(item.channels)))
        for channel in item.channels:
            parts.append(I32.pack(len(channel)) + struct.pack(f"<{len(channel)}f", *channel))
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
                _enc_cstr(s.name) + I32.pack(len(s.markers)) + _enc_points(s.markers)
                for s in frame.marker_sets
            ),
        ),
        (len(frame.other_markers), _enc_points(frame.other_markers)),
        (len(frame.rigid_bodies), _enc_bodies(frame.rigid_bodies)),
        (
            len(frame.skeletons),
            b"".join(I32x2.pack(s.id, len(s.bodies)) + _enc_bodies(s.bodies) for s in frame.skeletons),
        ),
    ]
    if v41:
        sections.append(
            (
                len(frame.assets),
                b"".join(
                    I32x2.pack(a.id, len(a.bodies))
                    + _enc_bodies(a.bodies)
                    + I32.pack(len(a.markers))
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
    parts = [I32.pack(frame.frame_number)]
    for n, body in sections:
        parts.append(I32x2.pack(n, len(body)) if v41 else I32.pack(n))
        parts.append(body)
    parts.append(
        SUFFIX_HEAD.pack(
            frame.timecode,
            frame.timecode_subframe,
            frame.timestamp,
            frame.stamp_mid_exposure,
            frame.stamp_data_received,
            frame.stamp_transmit,
        )
    )
    if v41 and frame.precision_timestamp is not None:
        parts.append(PRECISION.pack(*frame.precision_timestamp))
    parts.append(SUFFIX_TAIL.pack(frame.params, frame.end_tag))
    payload = b"".join(parts)
    return HEADER.pack(NAT_FRAMEOFDATA, len(payload)) + payload
