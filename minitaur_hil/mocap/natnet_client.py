"""NatNet client (OptiTrack Motive) behind :class:`MocapSource`: unicast and multicast.

One receive thread owns both sockets. Unicast: NAT_CONNECT from the command socket (frames come back to
it, as Motive sends them to the address that connected), keep-alive about once a second. Multicast: the
data socket joins the group on the chosen local interface; the command socket still asks the server for
its info, model definitions and echoes when a server address is known. Datagrams from any other address
than the server's are dropped. The loop never raises: every failure is counted and the loop goes on.
"""

from __future__ import annotations

import logging
import selectors
import socket
import threading
import time
from typing import Any

from minitaur_hil.mocap.drops import DropReason
from minitaur_hil.mocap.natnet_messages import (
    ConnectRequest,
    MessageId,
    ServerInfo,
    encode_echo_request,
    packet,
)
from minitaur_hil.mocap.natnet_protocol import NatNetProtocol, UpAxis
from minitaur_hil.mocap.source import DEFAULT_QUEUE_SIZE, Clock, MocapSource

log = logging.getLogger(__name__)

DEFAULT_COMMAND_PORT = 1510
DEFAULT_DATA_PORT = 1511
DEFAULT_MULTICAST_GROUP = "239.255.42.99"
RECV_BUFFER = 65536
SOCKET_RCVBUF = 4 * 1024 * 1024
_MAX_PENDING_ECHOES = 64
_FAST_ECHOES = 10  # the first echoes go out quickly so latency is known within a second of connecting


def local_ip_towards(host: str) -> str:
    """The local address the kernel would use to reach ``host`` (no packet is sent)."""
    if host.startswith("127."):
        return "127.0.0.1"
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.connect((host, 9))
        address: str = probe.getsockname()[0]
        return address
    except OSError:
        return "127.0.0.1"
    finally:
        probe.close()


class NatNetClient(MocapSource):
    """Rigid-body poses from a NatNet server.

    :param server: the server's IP address (frames from other addresses are dropped); required for
        unicast; for multicast None accepts any sender and skips the command channel.
    :param command_port: the server's command port (Motive: 1510).
    :param multicast_group: join this group for frames (multicast mode); None = unicast.
    :param data_port: multicast data port to bind (Motive: 1511); in unicast, the local data-socket port
        (0 = ephemeral; set 1511 for servers that send to client:1511).
    :param interface: local IP to bind and to join the group on; default: the address routing to the
        server (loopback for a loopback server).
    :param version: NatNet (major, minor) to decode frames with until NAT_SERVERINFO arrives, or when the
        server's version is refused; None drops frames until the server has told its version.
    :param up_axis: "y" if Motive streams its default Y-up (converted to Z-up here), "z" if set to Z-up.
    :param keepalive_s: unicast keep-alive period, seconds.
    :param echo_interval_s: period of clock-sync echo requests, seconds (0 disables them).
    :param connect_retry_s: NAT_CONNECT is repeated this often until NAT_SERVERINFO arrives, seconds.
    """

    def __init__(
        self,
        server: str | None,
        command_port: int = DEFAULT_COMMAND_PORT,
        *,
        multicast_group: str | None = None,
        data_port: int | None = None,
        interface: str | None = None,
        version: tuple[int, int] | None = None,
        up_axis: UpAxis = "y",
        keepalive_s: float = 1.0,
        echo_interval_s: float = 1.0,
        connect_retry_s: float = 1.0,
        queue_size: int = DEFAULT_QUEUE_SIZE,
        clock: Clock = time.monotonic,
    ) -> None:
        super().__init__(queue_size=queue_size, clock=clock)
        if server is None and multicast_group is None:
            raise ValueError("unicast NatNet needs a server address")
        self.server = server
        self.command_port = command_port
        self.multicast_group = multicast_group
        self.data_port = data_port if data_port is not None else (DEFAULT_DATA_PORT if multicast_group else 0)
        self.interface = interface or (local_ip_towards(server) if server else "127.0.0.1")
        self.keepalive_s = keepalive_s
        self.echo_interval_s = echo_interval_s
        self.connect_retry_s = connect_retry_s
        self.protocol = NatNetProtocol(self._drop, self._count, version=version, up_axis=up_axis)
        self._pending_echo: dict[int, float] = {}
        self._echoes_sent = 0
        self._cmd: socket.socket | None = None
        self._data: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._connected = threading.Event()

    # -- public state ------------------------------------------------------------------------------------

    @property
    def server_info(self) -> ServerInfo | None:
        return self.protocol.server_info

    @property
    def names(self) -> dict[int, str]:
        """Rigid-body names from the server's model definitions, by id."""
        return dict(self.protocol.names)

    @property
    def clock_offset(self) -> float | None:
        """Estimated server clock − local clock in seconds (None before the first echo)."""
        return self.protocol.clock.offset

    def wait_connected(self, timeout: float) -> bool:
        """Block until NAT_SERVERINFO arrived (or, without a server, the sockets are up)."""
        return self._connected.wait(timeout)

    # -- lifecycle ---------------------------------------------------------------------------------------

    def _start(self) -> None:
        sockets: list[socket.socket] = []
        try:
            if self.server is not None:
                cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sockets.append(cmd)
                self._set_rcvbuf(cmd)
                cmd.bind((self.interface, 0))
                self._cmd = cmd
            data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sockets.append(data)
            self._set_rcvbuf(data)
            if self.multicast_group is not None:
                data.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                try:
                    # Binding the group address (Linux) receives only that group's datagrams.
                    data.bind((self.multicast_group, self.data_port))
                except OSError:
                    data.bind(("", self.data_port))
                membership = socket.inet_aton(self.multicast_group) + socket.inet_aton(self.interface)
                data.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, membership)
            else:
                data.bind((self.interface, self.data_port))
            self._data = data
        except OSError:
            for sock in sockets:
                sock.close()
            self._cmd = self._data = None
            raise
        for sock in sockets:
            sock.setblocking(False)
        if self.server is None:
            self._connected.set()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="natnet-client", daemon=True)
        self._thread.start()

    def _close(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        if self._cmd is not None and self.multicast_group is None:
            self._send(packet(MessageId.DISCONNECT))
        for sock in (self._cmd, self._data):
            if sock is not None:
                sock.close()
        self._cmd = self._data = None

    @staticmethod
    def _set_rcvbuf(sock: socket.socket) -> None:
        try:
            # Small receive buffers silently truncate large frames; Linux caps this at net.core.rmem_max.
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SOCKET_RCVBUF)
        except OSError:
            pass

    # -- the receive loop --------------------------------------------------------------------------------

    def _run(self) -> None:
        selector = selectors.DefaultSelector()
        for sock in (self._cmd, self._data):
            if sock is not None:
                selector.register(sock, selectors.EVENT_READ)
        next_connect = next_keepalive = next_echo = next_modeldef = 0.0
        try:
            while not self._stop.is_set():
                try:
                    now = time.monotonic()
                    if self._cmd is not None:
                        next_connect, next_keepalive, next_echo, next_modeldef = self._periodic(
                            now, next_connect, next_keepalive, next_echo, next_modeldef
                        )
                    for key, _ in selector.select(timeout=0.05):
                        self._receive_all(key.fileobj)
                except Exception:  # the loop must survive anything, including our own bugs
                    self._drop(DropReason.INTERNAL_ERROR)
                    log.exception("NatNet receive loop error")
                    self._stop.wait(0.05)
        finally:
            selector.close()

    def _periodic(
        self, now: float, n_connect: float, n_keep: float, n_echo: float, n_model: float
    ) -> tuple[float, float, float, float]:
        protocol = self.protocol
        if protocol.server_info is None:
            if now >= n_connect:
                self._send(ConnectRequest(name="minitaur-hil").encode(MessageId.CONNECT))
                self._count("connect_sent", 1)
                n_connect = now + self.connect_retry_s
        else:
            self._connected.set()
            if protocol.modeldef_wanted and now >= n_model:
                self._send(packet(MessageId.REQUEST_MODELDEF))
                n_model = now + 0.5
            if self.echo_interval_s > 0 and now >= n_echo:
                self._send_echo(now)
                fast = self._echoes_sent < _FAST_ECHOES
                n_echo = now + (min(0.05, self.echo_interval_s) if fast else self.echo_interval_s)
        if self.multicast_group is None and now >= n_keep:
            self._send(packet(MessageId.KEEPALIVE))
            n_keep = now + self.keepalive_s
        return n_connect, n_keep, n_echo, n_model

    def _send_echo(self, now: float) -> None:
        t_send = self._now()
        stamp = int(t_send * 1e9) & 0xFFFFFFFFFFFFFFFF
        if len(self._pending_echo) >= _MAX_PENDING_ECHOES:
            self._pending_echo.clear()  # unanswered echoes: a lossy link, start over
        self._pending_echo[stamp] = t_send
        self._echoes_sent += 1
        self._send(encode_echo_request(stamp))

    def _send(self, datagram: bytes) -> None:
        sock = self._cmd
        if sock is None or self.server is None:
            return
        try:
            sock.sendto(datagram, (self.server, self.command_port))
        except OSError as exc:
            self._drop(DropReason.SOCKET_ERROR)
            log.debug("send to %s:%s failed: %s", self.server, self.command_port, exc)

    def _receive_all(self, fileobj: Any) -> None:
        sock: socket.socket = fileobj
        # Drain everything queued, so the newest frame is never stuck behind stale ones.
        for _ in range(1024):
            try:
                datagram, address = sock.recvfrom(RECV_BUFFER)
            except BlockingIOError:
                return
            except OSError as exc:
                # e.g. ECONNREFUSED after an ICMP port-unreachable from a server that is not up yet
                self._drop(DropReason.SOCKET_ERROR)
                log.debug("recv failed: %s", exc)
                return
            self.handle_datagram(datagram, address[0], self._now())

    def handle_datagram(self, datagram: bytes, source_ip: str, t_receive: float) -> None:
        """Process one datagram as if received from ``source_ip`` at ``t_receive`` (tests use this)."""
        self._count("datagrams", 1)
        if self.server is not None and source_ip != self.server:
            self._drop(DropReason.FOREIGN_SOURCE)
            return
        try:
            samples = self.protocol.handle(datagram, t_receive, self._pending_echo)
        except Exception:  # defence in depth: a decoder bug drops this datagram, not the stream
            self._drop(DropReason.INTERNAL_ERROR)
            log.exception("NatNet datagram handling failed")
            return
        if samples:
            self._publish(samples)
