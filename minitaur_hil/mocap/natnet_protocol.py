"""The NatNet client's protocol state, without sockets: datagram in, samples out.

Kept apart from the socket/thread code so the whole receive path (header, version, consistency gate,
frame ordering, conversion to samples) can be driven directly by fixture and fuzz tests. Nothing here
raises on bad input: every rejection is a :class:`DropReason` handed to the ``drop`` callback.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Literal

from minitaur_hil.mocap.clock import EchoClockOffset
from minitaur_hil.mocap.drops import DropReason, ParseError
from minitaur_hil.mocap.natnet_frame import (
    RB_PARAM_TRACKED,
    FrameLayout,
    FrameOfData,
    decode_frame,
    layout_for_version,
)
from minitaur_hil.mocap.natnet_messages import (
    UNRECOGNIZED_REQUEST_ALT,
    MessageId,
    ServerInfo,
    decode_echo_response,
    decode_modeldef,
    split_packet,
)
from minitaur_hil.mocap.sample import MocapSample, pose_is_valid

log = logging.getLogger(__name__)

UpAxis = Literal["y", "z"]

#: A body that moves further than this between consecutive frames has probably swapped ids (metres;
#: paparazzi issue #2023 uses ~75 cm).
DEFAULT_JUMP_THRESHOLD_M = 0.75
#: A frame number this far behind the last one means the server restarted, not a reordered datagram.
RESTART_BACKWARD_FRAMES = 1000
#: Echo-based latencies outside this range are stamp garbage; fall back to the stamp difference.
_PLAUSIBLE_LATENCY_S = (-0.01, 1.0)
#: How often to re-request model definitions while a streamed body has no name, seconds.
_UNNAMED_RETRY_S = 2.0

_IGNORED_IDS = frozenset(
    {
        MessageId.RESPONSE,
        MessageId.MESSAGE_STRING,
        MessageId.UNRECOGNIZED_REQUEST,
        UNRECOGNIZED_REQUEST_ALT,
        MessageId.DISCONNECT_BY_TIMEOUT,
        # Client -> server messages seen on a shared multicast group or in a capture.
        MessageId.CONNECT,
        MessageId.REQUEST,
        MessageId.REQUEST_MODELDEF,
        MessageId.REQUEST_FRAMEOFDATA,
        MessageId.DISCONNECT,
        MessageId.KEEPALIVE,
        MessageId.ECHO_REQUEST,
        MessageId.DISCOVERY,
    }
)


def version_supported(version: tuple[int, int, int, int]) -> bool:
    """NatNet 3.0 up to 4.x; 0.0.0.0, 2.x and 5+ are refused (docs/reference/natnet.md §14 case 16)."""
    return 3 <= version[0] < 5


def system_latency(frame: FrameOfData, frequency: float) -> float | None:
    """(Transmit − CameraMidExposure)/f in seconds, or None when the stamps cannot give it."""
    mid, tx = frame.stamp_mid_exposure, frame.stamp_transmit
    if frequency <= 0 or mid == 0 or tx < mid:
        return None
    return (tx - mid) / frequency


def software_latency(frame: FrameOfData, frequency: float) -> float | None:
    """(Transmit − CameraDataReceived)/f in seconds, or None when the stamps cannot give it."""
    received, tx = frame.stamp_data_received, frame.stamp_transmit
    if frequency <= 0 or received == 0 or tx < received:
        return None
    return (tx - received) / frequency


class NatNetProtocol:
    """Decodes datagrams from one NatNet server into :class:`MocapSample` s.

    :param drop: called with the reason whenever a datagram or frame is thrown away.
    :param count: called with an event name for non-drop events (frames, gaps, version mismatches, …).
    :param version: NatNet (major, minor) to decode frames with before (or instead of a refused)
        NAT_SERVERINFO; None drops such frames.
    :param up_axis: "y" (Motive's default: converted to Z-up) or "z" (Motive already streams Z-up).
    :param clock_frequency: host tick rate to assume before NAT_SERVERINFO tells it (ticks/s).
    """

    def __init__(
        self,
        drop: Callable[[DropReason], None],
        count: Callable[[str, int], None],
        *,
        version: tuple[int, int] | None = None,
        up_axis: UpAxis = "y",
        clock_frequency: int = 0,
        jump_threshold_m: float = DEFAULT_JUMP_THRESHOLD_M,
    ) -> None:
        self._drop = drop
        self._count = count
        self.configured_version = version
        self.up_axis = up_axis
        self.jump_threshold_m = jump_threshold_m
        self.server_info: ServerInfo | None = None
        self.clock_frequency = clock_frequency
        self.names: dict[int, str] = {}
        self.clock = EchoClockOffset()
        self.modeldef_wanted = False
        self.modeldef_received = False
        self._last_frame: int | None = None
        self._last_transmit = 0
        self._last_pos: dict[int, tuple[float, float, float]] = {}
        self._warned_mismatch = False
        self._last_modeldef_t = -math.inf

    @property
    def layout(self) -> FrameLayout | None:
        """The frame layout in force: the server's announced version, else the configured one."""
        info = self.server_info
        if info is not None:
            return layout_for_version(info.natnet_version[0], info.natnet_version[1])
        if self.configured_version is not None:
            return layout_for_version(*self.configured_version)
        return None

    @property
    def version(self) -> tuple[int, int] | None:
        info = self.server_info
        if info is not None:
            return info.natnet_version[0], info.natnet_version[1]
        return self.configured_version

    def handle(
        self, datagram: bytes, t_receive: float, pending_echo: dict[int, float] | None = None
    ) -> list[MocapSample]:
        """Decode one datagram received at local time ``t_receive``; returns the samples it carried.

        :param pending_echo: echo requests in flight (client stamp -> local send time), for echo replies.
        """
        try:
            message_id, payload = split_packet(datagram)
        except ParseError as exc:
            self._drop(exc.reason)
            return []
        if message_id == MessageId.FRAMEOFDATA:
            return self._on_frame(payload, t_receive)
        if message_id == MessageId.SERVER_INFO:
            self._on_server_info(payload)
        elif message_id == MessageId.MODELDEF:
            self._on_modeldef(payload)
        elif message_id == MessageId.ECHO_RESPONSE:
            self._on_echo(payload, t_receive, pending_echo)
        elif message_id in _IGNORED_IDS:
            self._count("ignored_messages", 1)
        else:
            self._drop(DropReason.UNKNOWN_MESSAGE)
        return []

    # -- message handlers --------------------------------------------------------------------------------

    def _on_server_info(self, payload: bytes) -> None:
        try:
            info = ServerInfo.decode(payload)
        except ParseError as exc:
            self._drop(exc.reason)
            return
        if not version_supported(info.natnet_version):
            self._drop(DropReason.UNSUPPORTED_VERSION)
            log.error("refusing NatNet %s from %r", ".".join(map(str, info.natnet_version)), info.name)
            return
        if self.server_info is None or self.server_info.natnet_version != info.natnet_version:
            self.modeldef_wanted = True
        self.server_info = info
        self.clock_frequency = info.clock_frequency
        self._count("server_info", 1)

    def _on_modeldef(self, payload: bytes) -> None:
        version = self.version
        if version is None:
            self._drop(DropReason.NO_SERVER_INFO)
            return
        try:
            defs = decode_modeldef(payload, version)
        except ParseError:
            self._drop(DropReason.BAD_MODELDEF)
            return
        self.names = defs.rigid_body_names()
        self.modeldef_wanted = False
        self.modeldef_received = True
        self._count("model_definitions", 1)

    def _on_echo(self, payload: bytes, t_receive: float, pending: dict[int, float] | None) -> None:
        try:
            stamp, ticks = decode_echo_response(payload)
        except ParseError as exc:
            self._drop(exc.reason)
            return
        t_send = None if pending is None else pending.pop(stamp, None)
        if t_send is None:  # not ours (another client on the group) or a late duplicate
            self._count("echo_unmatched", 1)
            return
        if self.clock.add(t_send, t_receive, ticks, self.clock_frequency):
            self._count("echo", 1)

    # -- frames ------------------------------------------------------------------------------------------

    def decode(self, payload: bytes) -> FrameOfData | None:
        """Decode a frame payload with the layout in force, trying the other layout once on failure."""
        layout = self.layout
        if layout is None:
            self._drop(DropReason.NO_SERVER_INFO)
            return None
        try:
            return decode_frame(payload, layout)
        except ParseError as first:
            try:
                frame = decode_frame(payload, layout.other)
            except ParseError:
                self._drop(first.reason)
                return None
        self._count("version_mismatch", 1)
        if not self._warned_mismatch:
            self._warned_mismatch = True
            log.error(
                "NatNet frames do not match the announced %s layout; they parse as %s",
                layout.value,
                layout.other.value,
            )
        return frame

    def _on_frame(self, payload: bytes, t_receive: float) -> list[MocapSample]:
        frame = self.decode(payload)
        if frame is None:
            return []
        number = frame.frame_number
        last = self._last_frame
        if last is not None:
            # int32 frame numbers wrap; compare modulo 2**32 as a signed difference.
            diff = ((number - last + 2**31) % 2**32) - 2**31
            if diff == 0:
                self._drop(DropReason.DUPLICATE_FRAME)
                return []
            if diff < 0:
                if diff > -RESTART_BACKWARD_FRAMES:
                    self._drop(DropReason.STALE_FRAME)
                    return []
                self._count("frame_restart", 1)
                self._last_transmit = 0
            elif diff > 1:
                self._count("frame_gaps", 1)
                self._count("frames_missed", diff - 1)
        self._last_frame = number
        self._count("frames", 1)
        if frame.models_changed and self.modeldef_received:
            self.modeldef_wanted = True
        elif t_receive - self._last_modeldef_t > _UNNAMED_RETRY_S and any(
            rb.id not in self.names for rb in frame.rigid_bodies
        ):
            # A body with no name yet: ask again now and then (the server may have added it silently).
            self._last_modeldef_t = t_receive
            self.modeldef_wanted = True
        return self._samples(frame, t_receive)

    def _timing(self, frame: FrameOfData, t_receive: float) -> tuple[float, float | None]:
        f = self.clock_frequency
        tx = frame.stamp_transmit
        monotonic = tx >= self._last_transmit
        self._last_transmit = tx
        stamp_latency = system_latency(frame, f)
        if stamp_latency is None or not monotonic:
            return t_receive, None
        offset = self.clock.offset
        if offset is not None:
            latency = t_receive - (frame.stamp_mid_exposure / f - offset)
            if _PLAUSIBLE_LATENCY_S[0] <= latency <= _PLAUSIBLE_LATENCY_S[1]:
                return t_receive - latency, latency
        # No usable clock offset: exposure = receive − stamped latency (transit unknown, sub-ms wired).
        return t_receive - stamp_latency, stamp_latency

    def _samples(self, frame: FrameOfData, t_receive: float) -> list[MocapSample]:
        t_local, latency = self._timing(frame, t_receive)
        bodies = frame.rigid_bodies
        duplicates: set[int] = set()
        if len(bodies) > 1:
            ids = [rb.id for rb in bodies]
            if len(set(ids)) != len(ids):
                duplicates = {i for i in ids if ids.count(i) > 1}
        convert = self.up_axis == "y"
        names, last_pos, threshold = self.names, self._last_pos, self.jump_threshold_m
        number, timestamp = frame.frame_number, frame.timestamp
        out = []
        for body_id, x, y, z, qx, qy, qz, qw, error, params in bodies:
            # Y-up -> Z-up inline (see axes.py): this loop runs per body per frame.
            pos = (x, -z, y) if convert else (x, y, z)
            quat = (qx, -qz, qy, qw) if convert else (qx, qy, qz, qw)
            valid = pose_is_valid(pos, quat) and 0.0 <= error < math.inf
            seen = bool(params & RB_PARAM_TRACKED)
            tracked = seen and valid
            flags: tuple[str, ...] = ()
            if not tracked:
                flags = (
                    ("untracked",)
                    if valid
                    else (("invalid_pose",) if seen else ("untracked", "invalid_pose"))
                )
            if body_id in duplicates:
                flags += ("duplicate_id",)
            elif tracked:
                previous = last_pos.get(body_id)
                if previous is not None and math.dist(previous, pos) > threshold:
                    flags = ("jump",)
                last_pos[body_id] = pos
            out.append(
                MocapSample(
                    number,
                    body_id,
                    names.get(body_id, ""),
                    pos,
                    quat,
                    tracked,
                    error,
                    timestamp,
                    t_local,
                    t_receive,
                    latency,
                    valid,
                    flags,
                )
            )
        return out
