"""A NatNet server for the emulator, tests and lab checks: Motive's command port and frame stream.

It answers NAT_CONNECT/NAT_DISCOVERY with NAT_SERVERINFO, model-definition, echo, keep-alive and
NAT_REQUEST messages on the command port, and sends NAT_FRAMEOFDATA either unicast (to every client that
connected or kept alive recently, at the address that sent it, as Motive does) or to a multicast group.
Frames go out when :meth:`NatNetServer.send_frame` is called (a lockstep emulator, at sim time) or from a
streaming thread at ``rate_hz`` that asks a pose-provider callable for the bodies.

Poses are given in the robot's Z-up world; the server converts them to Motive's default Y-up on the wire.
"""

from __future__ import annotations

import logging
import math
import random
import socket
import struct
import threading
import time
from collections.abc import Callable, Sequence
from typing import Literal, Self

from minitaur_hil.mocap.axes import position_zup_to_yup, quat_zup_to_yup
from minitaur_hil.mocap.drops import ParseError
from minitaur_hil.mocap.natnet_faults import PROFILES, NatNetFaults
from minitaur_hil.mocap.natnet_frame import (
    FRAME_PARAM_MODELS_CHANGED,
    RB_PARAM_TRACKED,
    FrameLayout,
    FrameOfData,
    RigidBodyData,
    encode_frame,
    layout_for_version,
)
from minitaur_hil.mocap.natnet_messages import (
    UNRECOGNIZED_REQUEST_ALT,
    MessageId,
    ModelDefinitions,
    RigidBodyDescription,
    ServerInfo,
    Version,
    decode_c_string,
    decode_echo_request,
    encode_echo_response,
    encode_modeldef,
    packet,
    split_packet,
)
from minitaur_hil.mocap.sample import RigidBodyPose

__all__ = ["NatNetFaults", "NatNetServer", "RigidBodyPose"]

log = logging.getLogger(__name__)

Profile = Literal["4.1", "3.1"]
PoseProvider = Callable[[], Sequence[RigidBodyPose]]

DEFAULT_MULTICAST_GROUP = "239.255.42.99"
_MODELS_CHANGED_FRAMES = 120  # keep the flag up this long so a client that lost one frame still sees it
_F32 = struct.Struct("<f")
_I32 = struct.Struct("<i")


class NatNetServer:
    """A Motive stand-in on ``host`` (loopback by default).

    :param host: address the command and data sockets bind to.
    :param command_port: command port (0 = ephemeral; read :attr:`command_port` after :meth:`start`).
    :param data_port: port frames are sent from, and the multicast destination port (0 = ephemeral).
    :param profile: "4.1" (Motive 3.1, NatNet 4.1 layout) or "3.1" (NatNet 3.x layout).
    :param multicast_group: send frames to this group instead of unicast to connected clients.
    :param rate_hz: frame rate of the streaming thread (only started when ``pose_provider`` is given).
    :param pose_provider: called once per frame by the streaming thread for the bodies to send.
    :param clock_frequency: host tick rate announced in NAT_SERVERINFO (ticks per second).
    :param unicast_data_port: send unicast frames to the client's IP at this port instead of the address
        that connected (for clients that bind 1511); never both, which would duplicate frames.
    :param client_timeout_s: a unicast client that neither connected nor kept alive this long stops
        receiving frames.
    :param seed: seed of the fault-injection random generator.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        command_port: int = 0,
        data_port: int = 0,
        profile: Profile = "4.1",
        *,
        multicast_group: str | None = None,
        rate_hz: float = 120.0,
        pose_provider: PoseProvider | None = None,
        clock_frequency: int = 10_000_000,
        server_name: str = "Motive",
        unicast_data_port: int | None = None,
        client_timeout_s: float = 10.0,
        faults: NatNetFaults | None = None,
        seed: int | None = None,
    ) -> None:
        if profile not in PROFILES:
            raise ValueError(f"profile must be one of {sorted(PROFILES)}, got {profile!r}")
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.host = host
        self._requested_ports = (command_port, data_port)
        self.profile: Profile = profile
        self.multicast_group = multicast_group
        self.rate_hz = rate_hz
        self.pose_provider = pose_provider
        self.clock_frequency = clock_frequency
        self.server_name = server_name
        self.client_timeout_s = client_timeout_s
        self.unicast_data_port = unicast_data_port
        self.faults = faults or NatNetFaults()
        self._rng = random.Random(seed)
        self._lock = threading.Lock()
        self._clients: dict[tuple[str, int], float] = {}
        self._frame_number = 0
        self._last_tracked: dict[int, RigidBodyData] = {}
        self._models: dict[int, str] = {}
        self._models_changed_left = 0
        self._t0 = time.monotonic()
        self._cmd: socket.socket | None = None
        self._data: socket.socket | None = None
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self.frames_sent = 0
        self.requests_served = 0

    # -- lifecycle ---------------------------------------------------------------------------------------

    def start(self) -> None:
        """Bind the sockets and start the command thread (and the streaming thread, with a provider)."""
        if self._cmd is not None:
            return
        cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            cmd.bind((self.host, self._requested_ports[0]))
            cmd.settimeout(0.1)
            data.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            data.bind((self.host, self._requested_ports[1]))
            if self.multicast_group is not None:
                data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(self.host))
                data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
                data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        except OSError:
            cmd.close()
            data.close()
            raise
        self._cmd, self._data = cmd, data
        self._stop.clear()
        self._threads = [threading.Thread(target=self._serve_commands, name="natnet-server-cmd", daemon=True)]
        if self.pose_provider is not None:
            self._threads.append(
                threading.Thread(target=self._stream, name="natnet-server-stream", daemon=True)
            )
        for thread in self._threads:
            thread.start()

    def close(self) -> None:
        """Stop the threads and close the sockets. Safe to call more than once."""
        self._stop.set()
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(timeout=2.0)
        self._threads = []
        for sock in (self._cmd, self._data):
            if sock is not None:
                sock.close()
        self._cmd = self._data = None

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- addresses ---------------------------------------------------------------------------------------

    @property
    def command_port(self) -> int:
        if self._cmd is None:
            raise RuntimeError("NatNetServer not started")
        port: int = self._cmd.getsockname()[1]
        return port

    @property
    def data_port(self) -> int:
        if self._data is None:
            raise RuntimeError("NatNetServer not started")
        port: int = self._data.getsockname()[1]
        return port

    @property
    def url(self) -> str:
        """The source URL a client opens: natnet://HOST:PORT, or natnet+multicast://GROUP:PORT?server=HOST."""
        if self.multicast_group is not None:
            return (
                f"natnet+multicast://{self.multicast_group}:{self.data_port}"
                f"?server={self.host}&interface={self.host}&command_port={self.command_port}"
            )
        return f"natnet://{self.host}:{self.command_port}"

    @property
    def clients(self) -> list[tuple[str, int]]:
        """Unicast clients currently receiving frames."""
        with self._lock:
            return list(self._clients)

    @property
    def frame_number(self) -> int:
        """Number of the last frame built (sent or dropped)."""
        return self._frame_number

    def ticks(self) -> int:
        """The server's host clock in ticks (the QPC stand-in: monotonic time since start x frequency)."""
        return int((time.monotonic() - self._t0) * self.clock_frequency)

    @property
    def natnet_version(self) -> Version:
        return self.faults.announce_version or PROFILES[self.profile][1]

    # -- frames ------------------------------------------------------------------------------------------

    def send_frame(self, bodies: Sequence[RigidBodyPose], timestamp: float | None = None) -> int:
        """Build and send one NAT_FRAMEOFDATA; returns its frame number.

        :param bodies: rigid bodies in the robot's Z-up world frame.
        :param timestamp: the frame's mocap timestamp in seconds (sim time for a lockstep emulator);
            ``frame_number / rate_hz`` when None.
        """
        faults = self.faults
        with self._lock:
            self._frame_number += 1
            number = self._frame_number
            self._update_models(bodies)
            params = FRAME_PARAM_MODELS_CHANGED if self._models_changed_left > 0 else 0
            if self._models_changed_left > 0:
                self._models_changed_left -= 1
            wire = tuple(self._wire_body(b, faults) for b in bodies)
        f = self.clock_frequency
        transmit = self.ticks()
        mid = max(0, transmit - int(faults.latency_s * f))
        received = max(mid, transmit - int(min(faults.latency_s, 0.0002) * f))
        frame = FrameOfData(
            frame_number=number,
            rigid_bodies=wire,
            timestamp=number / self.rate_hz if timestamp is None else float(timestamp),
            stamp_mid_exposure=mid,
            stamp_data_received=received,
            stamp_transmit=transmit,
            params=params,
            precision_timestamp=(0, 0),
        )
        layout = layout_for_version(*self._announced_layout_version())
        if faults.version_mismatch:
            layout = layout.other
        if faults.drop_rate > 0 and self._rng.random() < faults.drop_rate:
            return number
        datagram = encode_frame(frame, layout)
        self._send_data(datagram)
        if faults.duplicate_rate > 0 and self._rng.random() < faults.duplicate_rate:
            self._send_data(datagram)
        return number

    def _announced_layout_version(self) -> tuple[int, int]:
        major, minor = PROFILES[self.profile][1][:2]
        return major, minor

    def _wire_body(self, body: RigidBodyPose, faults: NatNetFaults) -> RigidBodyData:
        if not body.tracked or body.id in faults.occluded:
            # Motive keeps the last tracked pose and clears tracking-valid (docs/reference/natnet.md §6).
            last = self._last_tracked.get(body.id)
            if last is not None:
                return last._replace(params=0)
        x, y, z = position_zup_to_yup(*body.pos)
        qx, qy, qz, qw = quat_zup_to_yup(*body.quat)
        if body.id in faults.nan_bodies:
            x = y = z = math.nan
        tracked = body.tracked and body.id not in faults.occluded
        data = RigidBodyData(
            body.id, x, y, z, qx, qy, qz, qw, body.mean_error, RB_PARAM_TRACKED if tracked else 0
        )
        if tracked:
            self._last_tracked[body.id] = data
        return data

    def _update_models(self, bodies: Sequence[RigidBodyPose]) -> None:
        models = {b.id: b.name for b in bodies}
        if models != self._models:
            # Flag it even for the first bodies: a client may have fetched the (empty) definitions already.
            self._models_changed_left = _MODELS_CHANGED_FRAMES
            self._models = models

    def _send_data(self, datagram: bytes) -> None:
        sock = self._data
        if sock is None:
            raise RuntimeError("NatNetServer not started")
        if self.multicast_group is not None:
            targets = [(self.multicast_group, self.data_port)]
        else:
            now = time.monotonic()
            with self._lock:
                stale = [a for a, seen in self._clients.items() if now - seen > self.client_timeout_s]
                for address in stale:
                    del self._clients[address]
                targets = list(self._clients)
            if self.unicast_data_port is not None:
                targets = sorted({(ip, self.unicast_data_port) for ip, _ in targets})
        for target in targets:
            try:
                sock.sendto(datagram, target)
            except OSError as exc:  # a vanished client must not stop the emulator
                log.debug("frame to %s failed: %s", target, exc)
        self.frames_sent += 1

    def _stream(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        provider = self.pose_provider
        assert provider is not None
        while not self._stop.is_set():
            try:
                self.send_frame(provider())
            except Exception:  # keep streaming: one bad provider call is not a reason to stop
                log.exception("pose provider failed")
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -period:  # fell far behind (suspended): resynchronise instead of bursting
                next_t = time.monotonic()
            elif delay > 0:
                self._stop.wait(delay)

    # -- commands ----------------------------------------------------------------------------------------

    def server_info(self) -> ServerInfo:
        app, _ = PROFILES[self.profile]
        raw = None
        if self.faults.name_garbage:
            name = self.server_name.encode()[:200] + b"\0"
            raw = name + bytes(self._rng.randrange(1, 256) for _ in range(256 - len(name)))
        return ServerInfo(
            name=self.server_name,
            app_version=app,
            natnet_version=self.natnet_version,
            clock_frequency=self.clock_frequency,
            data_port=self.data_port,
            multicast=self.multicast_group is not None,
            multicast_group=self.multicast_group or DEFAULT_MULTICAST_GROUP,
            raw_name_field=raw,
        )

    def model_definitions(self) -> ModelDefinitions:
        with self._lock:
            models = sorted(self._models.items())
        return ModelDefinitions(tuple(RigidBodyDescription(name, rid) for rid, name in models))

    def _serve_commands(self) -> None:
        sock = self._cmd
        assert sock is not None
        while not self._stop.is_set():
            try:
                datagram, address = sock.recvfrom(65536)
            except TimeoutError:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                continue
            try:
                reply = self._handle_command(datagram, address)
            except Exception:  # a malformed request must never stop the server
                log.exception("NatNet command from %s failed", address)
                continue
            if reply is not None:
                try:
                    sock.sendto(reply, address)
                except OSError as exc:
                    log.debug("reply to %s failed: %s", address, exc)

    def _handle_command(self, datagram: bytes, address: tuple[str, int]) -> bytes | None:
        try:
            message_id, payload = split_packet(datagram)
        except ParseError:
            return None
        self.requests_served += 1
        if message_id in (MessageId.CONNECT, MessageId.DISCOVERY):
            if message_id == MessageId.CONNECT:
                self._touch(address)
            return self.server_info().encode()
        if message_id == MessageId.KEEPALIVE:
            self._touch(address)
            return None
        if message_id == MessageId.DISCONNECT:
            with self._lock:
                self._clients.pop(address, None)
            return None
        if message_id == MessageId.REQUEST_MODELDEF:
            if self.faults.modeldef_unanswered > 0:
                self.faults.modeldef_unanswered -= 1
                return None
            with self._lock:
                self._models_changed_left = 0
            version = self.natnet_version
            return encode_modeldef(self.model_definitions(), (version[0], version[1]))
        if message_id == MessageId.ECHO_REQUEST:
            return encode_echo_response(decode_echo_request(payload), self.ticks())
        if message_id == MessageId.REQUEST:
            return self._handle_request(decode_c_string(payload))
        return packet(MessageId.UNRECOGNIZED_REQUEST) if message_id != UNRECOGNIZED_REQUEST_ALT else None

    def _handle_request(self, command: str) -> bytes:
        name, _, argument = command.partition(",")
        if name == "FrameRate":
            return packet(MessageId.RESPONSE, _F32.pack(self.rate_hz))
        if name == "AnalogSamplesPerMocapFrame":
            return packet(MessageId.RESPONSE, _I32.pack(0))
        if name == "Bitstream":
            if argument:
                if argument not in PROFILES:
                    return packet(MessageId.RESPONSE, b"Bitstream,unsupported\0")
                self.profile = argument  # type: ignore[assignment]
            major, minor = self._announced_layout_version()
            return packet(MessageId.RESPONSE, f"Bitstream,{major}.{minor}".encode() + b"\0")
        return packet(MessageId.UNRECOGNIZED_REQUEST)

    def _touch(self, address: tuple[str, int]) -> None:
        if self.multicast_group is not None:
            return
        with self._lock:
            self._clients[address] = time.monotonic()


def layout_of(profile: Profile) -> FrameLayout:
    """The frame layout a server profile streams."""
    major, minor = PROFILES[profile][1][:2]
    return layout_for_version(major, minor)
