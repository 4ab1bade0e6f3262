"""Vicon Tracker "UDP Object Stream" reader behind :class:`MocapSource` (docs/reference/vicon_qualisys.md §1).

No handshake: the Vicon PC pushes one datagram per frame to a configured address. Each datagram is
``uint32 frame; uint8 items`` then items ``uint8 id; uint16 size; char name[24]; 3 x float64 mm;
3 x float64 rad (Euler XYZ)``, packed little-endian. There is no validity flag and no timestamp, so an
all-zero pose (what Tracker sends for an occluded object) is reported untracked and the latency unknown.
"""

from __future__ import annotations

import logging
import math
import socket
import struct
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

from minitaur_hil.mocap.drops import DropReason, ParseError
from minitaur_hil.mocap.sample import MocapSample, Quat, Vec3, pose_is_valid
from minitaur_hil.mocap.source import DEFAULT_QUEUE_SIZE, Clock, MocapSource

log = logging.getLogger(__name__)

DEFAULT_VICON_PORT = 51001
ITEM_OBJECT = 0
OBJECT_DATA_BYTES = 72
NAME_BYTES = 24

_HEAD = struct.Struct("<IB")
_ITEM_HEAD = struct.Struct("<BH")
_OBJECT = struct.Struct("<24s6d")


@dataclass(frozen=True, slots=True)
class ViconObject:
    """One object as on the wire: translation in millimetres, rotation as Euler XYZ angles in radians."""

    name: str
    translation_mm: Vec3
    rotation_xyz: Vec3


def decode_vicon(datagram: bytes) -> tuple[int, list[ViconObject]]:
    """``(frame number, objects)``; items of other kinds are skipped by their size.

    :raises ParseError: for a short datagram, an item count or size that does not fit, or a bad size.
    """
    if len(datagram) < _HEAD.size:
        raise ParseError(DropReason.SHORT_DATAGRAM, f"{len(datagram)} B")
    frame, n_items = _HEAD.unpack_from(datagram, 0)
    if _HEAD.size + n_items * (_ITEM_HEAD.size + OBJECT_DATA_BYTES) > len(datagram):
        raise ParseError(DropReason.ABSURD_COUNT, f"{n_items} items in {len(datagram)} B")
    off = _HEAD.size
    objects = []
    for _ in range(n_items):
        if off + _ITEM_HEAD.size > len(datagram):
            raise ParseError(DropReason.TRUNCATED, f"item header at {off}")
        item_id, size = _ITEM_HEAD.unpack_from(datagram, off)
        off += _ITEM_HEAD.size
        if off + size > len(datagram):
            raise ParseError(DropReason.TRUNCATED, f"item of {size} B at {off}")
        if item_id == ITEM_OBJECT:
            if size < OBJECT_DATA_BYTES:
                raise ParseError(DropReason.BYTE_COUNT_MISMATCH, f"object item of {size} B")
            raw_name, tx, ty, tz, rx, ry, rz = _OBJECT.unpack_from(datagram, off)
            name = raw_name.split(b"\0", 1)[0].decode("utf-8", errors="replace")
            objects.append(ViconObject(name, (tx, ty, tz), (rx, ry, rz)))
        # Advance by the announced size, so a bigger item is skipped rather than misparsed.
        off += size
    return frame, objects


def encode_vicon(frame: int, objects: Sequence[ViconObject], buffer_size: int = 512) -> bytes:
    """One datagram, zero-padded to ``buffer_size`` like Tracker's fixed buffers."""
    parts = [_HEAD.pack(frame & 0xFFFFFFFF, len(objects))]
    for obj in objects:
        name = obj.name.encode("utf-8")[: NAME_BYTES - 1]
        parts.append(_ITEM_HEAD.pack(ITEM_OBJECT, OBJECT_DATA_BYTES))
        parts.append(_OBJECT.pack(name, *obj.translation_mm, *obj.rotation_xyz))
    data = b"".join(parts)
    return data + b"\0" * max(0, buffer_size - len(data))


def euler_xyz_to_quat(rx: float, ry: float, rz: float) -> Quat:
    """Intrinsic X-Y'-Z'' Euler angles (R = Rx Ry Rz) to a quaternion (x, y, z, w)."""
    cx, sx = math.cos(rx / 2), math.sin(rx / 2)
    cy, sy = math.cos(ry / 2), math.sin(ry / 2)
    cz, sz = math.cos(rz / 2), math.sin(rz / 2)
    return (
        sx * cy * cz + cx * sy * sz,
        cx * sy * cz - sx * cy * sz,
        cx * cy * sz + sx * sy * cz,
        cx * cy * cz - sx * sy * sz,
    )


class ViconSource(MocapSource):
    """Objects from a Vicon UDP object stream, as :class:`MocapSample` s (mm -> m; Vicon is Z-up).

    :param bind_ip: local address the stream is sent to (give the NIC facing the Vicon PC).
    :param port: UDP port (Tracker's default 51001; 0 = ephemeral, for tests).
    :param sender: accept datagrams only from this address (None = any).
    """

    def __init__(
        self,
        bind_ip: str = "127.0.0.1",
        port: int = DEFAULT_VICON_PORT,
        *,
        sender: str | None = None,
        queue_size: int = DEFAULT_QUEUE_SIZE,
        clock: Clock = time.monotonic,
    ) -> None:
        super().__init__(queue_size=queue_size, clock=clock)
        self.bind_ip = bind_ip
        self.port = port
        self.sender = sender
        self._ids: dict[str, int] = {}
        self._last_frame: int | None = None
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    @property
    def address(self) -> tuple[str, int]:
        """The bound (ip, port), after :meth:`start`."""
        if self._sock is None:
            raise RuntimeError("ViconSource not started")
        ip, port = self._sock.getsockname()[:2]
        return str(ip), int(port)

    def _start(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((self.bind_ip, self.port))
        except OSError:
            sock.close()
            raise
        sock.settimeout(0.1)
        self._sock = sock
        self._thread = threading.Thread(target=self._run, name="vicon-reader", daemon=True)
        self._thread.start()

    def _close(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _run(self) -> None:
        sock = self._sock
        assert sock is not None
        while not self._stop.is_set():
            try:
                datagram, address = sock.recvfrom(65536)
            except TimeoutError:
                continue
            except OSError:
                if not self._stop.is_set():
                    self._drop(DropReason.SOCKET_ERROR)
                    self._stop.wait(0.05)
                continue
            self.handle_datagram(datagram, address[0], self._now())

    def handle_datagram(self, datagram: bytes, source_ip: str, t_receive: float) -> None:
        """Process one datagram as if received from ``source_ip`` at ``t_receive``; never raises."""
        try:
            self._count("datagrams", 1)
            if self.sender is not None and source_ip != self.sender:
                self._drop(DropReason.FOREIGN_SOURCE)
                return
            try:
                frame, objects = decode_vicon(datagram)
            except ParseError as exc:
                self._drop(exc.reason)
                return
            if self._last_frame is not None:
                diff = ((frame - self._last_frame + 2**31) % 2**32) - 2**31
                if diff == 0:
                    self._drop(DropReason.DUPLICATE_FRAME)
                    return
                if -1000 < diff < 0:
                    self._drop(DropReason.STALE_FRAME)
                    return
                if diff > 1:
                    self._count("frame_gaps", 1)
                    self._count("frames_missed", diff - 1)
            self._last_frame = frame
            self._count("frames", 1)
            self._publish([self._sample(frame, obj, t_receive) for obj in objects])
        except Exception:  # never let one datagram stop the reader
            self._drop(DropReason.INTERNAL_ERROR)
            log.exception("Vicon datagram handling failed")

    def _sample(self, frame: int, obj: ViconObject, t_receive: float) -> MocapSample:
        body_id = self._ids.setdefault(obj.name, len(self._ids))
        tx, ty, tz = obj.translation_mm
        pos = (tx / 1000.0, ty / 1000.0, tz / 1000.0)
        quat = euler_xyz_to_quat(*obj.rotation_xyz)
        valid = pose_is_valid(pos, quat) and all(math.isfinite(a) for a in obj.rotation_xyz)
        occluded = obj.translation_mm == (0.0, 0.0, 0.0) and obj.rotation_xyz == (0.0, 0.0, 0.0)
        flags = tuple(f for f, on in (("untracked", occluded), ("invalid_pose", not valid)) if on)
        return MocapSample(
            frame=frame,
            body_id=body_id,
            name=obj.name,
            pos=pos,
            quat=quat,
            tracked=valid and not occluded,
            mean_error=None,
            t_mocap=None,
            t_local=t_receive,
            t_receive=t_receive,
            latency=None,
            valid=valid,
            flags=flags,
        )


class ViconSender:
    """Sends a Vicon UDP object stream to ``target`` (for ``mocap serve`` and tests)."""

    def __init__(
        self, target: tuple[str, int], *, bind_ip: str = "127.0.0.1", buffer_size: int = 512
    ) -> None:
        self.target = target
        self.buffer_size = buffer_size
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((bind_ip, 0))

    def send(self, frame: int, objects: Sequence[ViconObject]) -> None:
        self._sock.sendto(encode_vicon(frame, objects, self.buffer_size), self.target)

    def close(self) -> None:
        self._sock.close()
