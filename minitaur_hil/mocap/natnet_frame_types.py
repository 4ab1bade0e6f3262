"""NAT_FRAMEOFDATA item types, layouts and wire constants (docs/reference/natnet.md §5); the codec is in natnet_frame."""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from enum import Enum
from typing import NamedTuple

NAT_FRAMEOFDATA = 7
MAX_NAME_BYTES = 256

HEADER = struct.Struct("<HH")
I32 = struct.Struct("<i")
I32x2 = struct.Struct("<ii")
F32 = struct.Struct("<f")
F32x3 = struct.Struct("<3f")
RB = struct.Struct("<i3f4ffh")  # 38 bytes
LM = struct.Struct("<i3ffhf")  # 26 bytes
SUFFIX_HEAD = struct.Struct("<IIdQQQ")  # timecode, subframe, timestamp, 3 host tick stamps: 40 bytes
PRECISION = struct.Struct("<II")
SUFFIX_TAIL = struct.Struct("<hi")  # frame params, end-of-data tag

SUFFIX_BYTES_3 = SUFFIX_HEAD.size + SUFFIX_TAIL.size  # 46
SUFFIX_BYTES_41 = SUFFIX_BYTES_3 + PRECISION.size  # 54

# Minimal item sizes for "count x size <= remaining" checks before any loop (docs/reference/natnet.md §5).
MIN_MARKER_SET = 5
MIN_SKELETON = 8
MIN_ASSET = 12
MIN_ANALOG = 8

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
