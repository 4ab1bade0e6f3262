"""The socketcand protocol (rawmode): its grammar, both ways, and a server that bridges TCP clients to a local
python-can bus (the client is :mod:`minitaur_hil.can.socketcand_client`).

python-can ships only the socketcand *client*; this server lets a second process reach an in-process bus
(the emulator's virtual bus) with no kernel CAN support. Frames from a client go onto the local bus and to
the other clients; frames on the local bus go to every client. Bound to 127.0.0.1 unless told otherwise.

Usage::

    with SocketcandServer("virtual:robot", port=0) as server:     # or SocketcandServer(bus)
        print(server.port)       # then, in another process: open_bus(f"socketcand:127.0.0.1:{port}")

Protocol subset (as the python-can 4.6 client speaks it, ``docs/reference/can_transports.md`` §4): ``< hi >`` alone in its
own packet, ``< open CH >`` → ``< ok >``, ``< rawmode >`` → ``< ok >``, ``< send ID DLC b0 .. >`` from the
client, ``< frame ID SEC.USEC HEX >`` to it. Malformed client input is counted and dropped, never raised.

The grammar is socketcand's own, and nothing looser: an ID is hex digits only, 3 of them for a standard
identifier (≤ 0x7FF) or 8 for an extended one (≤ 0x1FFFFFFF); no sign, no ``0x``, no ``_`` (Python's ``int(x,
16)`` takes all three, which once relayed ``< send -5 1 00 >`` to the other clients as 0x7FB).
"""

from __future__ import annotations

import functools
import logging
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Self

import can

log = logging.getLogger(__name__)

_MAX_PENDING = 4096  # characters of an unterminated client command before it is discarded
#: Unsent bytes a client may fall behind by before it is dropped (about 10 s of a 200 Hz robot's frames).
CLIENT_BACKLOG_BYTES = 1 << 20
#: How long a client's socket may accept nothing, with frames waiting, before the client is dropped.
CLIENT_STALL_S = 2.0
#: Kernel send buffer per client (SO_SNDBUF; Linux doubles it): bounds how stale a slow client's frames get
#: before it counts as stalled (autotuning would let megabytes, tens of seconds of frames, pile up there).
CLIENT_SNDBUF_BYTES = 256 * 1024


@dataclass
class ServerCounters:
    clients: int = 0
    from_clients: int = 0
    to_clients: int = 0
    malformed: int = 0
    unknown_commands: int = 0
    send_errors: int = 0
    bus_errors: int = 0
    dropped_clients: int = 0  # clients dropped for not reading what they were sent


def format_frame(msg: can.Message) -> str:
    """``< frame ID SEC.USEC HEX >`` (ID 3 hex digits for standard, 8 for extended identifiers)."""
    ts = msg.timestamp or time.time()
    sec = int(ts)
    usec = int((ts - sec) * 1e6)
    if msg.is_error_frame:
        return f"< error {msg.arbitration_id & 0x1FFFFFFF:08X} {sec}.{usec:06d} >"
    ident = (
        f"{msg.arbitration_id & 0x1FFFFFFF:08X}"
        if msg.is_extended_id
        else f"{msg.arbitration_id & 0x7FF:03X}"
    )
    return f"< frame {ident} {sec}.{usec:06d} {bytes(msg.data).hex().upper()} >"


_HEX_DIGITS = frozenset("0123456789abcdefABCDEF")


def _hex(text: str, max_digits: int) -> int | None:
    """``text`` as an unsigned hex number of 1..``max_digits`` digits; None for anything else."""
    if not 0 < len(text) <= max_digits or not _HEX_DIGITS.issuperset(text):
        return None
    return int(text, 16)


def parse_id(text: str) -> tuple[int, bool] | None:
    """An identifier field: (id, is_extended) for 3 hex digits (≤ 0x7FF) or 8 (≤ 0x1FFFFFFF); else None."""
    if len(text) not in (3, 8):
        return None
    ident = _hex(text, 8)
    extended = len(text) == 8
    if ident is None or ident > (0x1FFFFFFF if extended else 0x7FF):
        return None
    return ident, extended


def format_send(msg: can.Message) -> str:
    """``< send ID DLC b0 .. >`` for a data frame; ValueError for what rawmode cannot carry or a CAN bus
    cannot hold (an id out of range is refused, never masked into another id)."""
    if msg.is_error_frame or msg.is_remote_frame or msg.is_fd or len(msg.data) > 8:
        raise ValueError("socketcand rawmode sends classic data frames of at most 8 bytes")
    limit = 0x1FFFFFFF if msg.is_extended_id else 0x7FF
    if not 0 <= msg.arbitration_id <= limit:
        raise ValueError(
            f"CAN id {msg.arbitration_id:#x} does not fit a {29 if msg.is_extended_id else 11}-bit id"
        )
    ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    data = "".join(f" {b:02X}" for b in msg.data)
    return f"< send {ident} {len(msg.data)}{data} >"


def parse_send(body: str) -> can.Message | None:
    """Parse the inside of ``< send ID DLC b0 b1 .. >``; None for anything malformed."""
    parts = body.split()
    if len(parts) < 3 or parts[0] != "send":
        return None
    ident = parse_id(parts[1])
    dlc = _hex(parts[2], 2)
    data = [byte for b in parts[3:] if (byte := _hex(b, 2)) is not None]
    if ident is None or dlc is None or dlc > 8 or len(data) != dlc or len(parts) != 3 + dlc:
        return None
    return can.Message(arbitration_id=ident[0], data=bytes(data), is_extended_id=ident[1])


def parse_frame(body: str) -> can.Message | None:
    """Parse the inside of ``< frame ID SEC.USEC HEX >`` or ``< error ID SEC.USEC .. >`` (server to client);
    None for anything malformed."""
    parts = body.split()
    if len(parts) < 3 or parts[0] not in ("frame", "error"):
        return None
    ident = parse_id(parts[1])
    sec, dot, usec = parts[2].partition(".")
    if (
        ident is None
        or dot != "."
        or not (sec.isdigit() and usec.isdigit() and sec.isascii() and usec.isascii())
    ):
        return None
    timestamp = float(parts[2])
    if parts[0] == "error":  # socketcand sends no detail: one zero byte, as python-can's client makes it
        return can.Message(
            timestamp=timestamp, arbitration_id=ident[0], is_extended_id=True, is_error_frame=True,
            data=b"\x00", is_rx=True,
        )  # fmt: skip
    if len(parts) > 4:
        return None
    hexdata = parts[3] if len(parts) == 4 else ""
    if len(hexdata) % 2 or len(hexdata) > 16 or not _HEX_DIGITS.issuperset(hexdata):
        return None
    return can.Message(
        timestamp=timestamp, arbitration_id=ident[0], is_extended_id=ident[1], data=bytes.fromhex(hexdata),
        is_rx=True,
    )  # fmt: skip


class _Client:
    """One connection. Text for it is sent without blocking from the calling thread (the bus thread, or the
    client that sent a frame); what the socket does not take at once is queued for the client's own writer
    thread, so a client that stops reading holds up nobody. Once its unsent backlog passes ``max_backlog``
    bytes, or its socket has taken nothing for ``stall_s`` while more waits, the client is dropped."""

    def __init__(
        self,
        sock: socket.socket,
        peer: str,
        *,
        max_backlog: int,
        stall_s: float,
        on_drop: Callable[[str], None],
    ) -> None:
        self.sock = sock
        self.peer = peer
        self.raw = False
        self.alive = True
        self.max_backlog = max_backlog
        self.stall_s = stall_s
        self._on_drop = on_drop
        self._cond = threading.Condition()
        self._queue: list[bytes] = []
        self._backlog = 0  # bytes queued or being written by the writer thread
        self._writing_since: float | None = None
        self.writer = threading.Thread(target=self._write_loop, name="socketcand-writer", daemon=True)

    def send_text(self, text: str) -> bool:
        """Send or queue ``text``; never blocks. False when the client is gone (or is dropped now)."""
        data = text.encode("ascii")
        with self._cond:
            if not self.alive:
                return False
            if not self._queue and self._writing_since is None:
                # The usual case: the socket takes it now, in order (nothing is queued or being written).
                try:
                    sent = self.sock.send(data, socket.MSG_DONTWAIT)
                except BlockingIOError:
                    sent = 0
                except OSError:
                    self._close_locked()
                    return False
                data = data[sent:]
                if not data:
                    return True
            stalled_s = 0.0 if self._writing_since is None else time.monotonic() - self._writing_since
            if self._backlog + len(data) <= self.max_backlog and stalled_s <= self.stall_s:
                self._queue.append(data)
                self._backlog += len(data)
                self._cond.notify()
                return True
            reason = (
                f"its socket took nothing for {stalled_s:.1f} s"
                if stalled_s > self.stall_s
                else f"{self._backlog} bytes of frames it did not read"
            )
            self._close_locked()
        self._on_drop(reason)
        return False

    def close(self) -> None:
        """Stop writing and wake both of the client's threads (the reader closes the socket)."""
        with self._cond:
            self._close_locked()

    def _close_locked(self) -> None:
        self.alive = False
        self._cond.notify_all()
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass

    def _write_loop(self) -> None:
        """Write what the non-blocking sends left over (blocking: only this client waits on its socket)."""
        while True:
            with self._cond:
                while self.alive and not self._queue:
                    self._cond.wait()
                if not self.alive:
                    return
                data = b"".join(self._queue)
                self._queue.clear()
                self._writing_since = time.monotonic()
            try:
                self.sock.sendall(data)
            except OSError:
                self.close()
                return
            with self._cond:
                self._backlog -= len(data)
                self._writing_since = None


class SocketcandServer:
    """Serve one local bus to socketcand clients (see the module docstring)."""

    def __init__(
        self,
        bus: can.BusABC | str,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        client_backlog_bytes: int = CLIENT_BACKLOG_BYTES,
        client_stall_s: float = CLIENT_STALL_S,
        client_sndbuf_bytes: int = CLIENT_SNDBUF_BYTES,
    ) -> None:
        """
        :param bus: a python-can bus, or a bus spec the server opens (and then shuts down on close).
        :param host: address to bind; 127.0.0.1 by default. Name another only on a trusted network: the
            protocol has no authentication and anyone connected can command the motors.
        :param port: TCP port; 0 picks a free one (read ``port`` after ``start()``).
        :param client_backlog_bytes: a client that falls this many unsent bytes behind is dropped.
        :param client_stall_s: a client whose socket accepts nothing for this long, with frames waiting, is
            dropped. Each client has its own writer, so a slow one never delays the bus or the other clients.
        :param client_sndbuf_bytes: the kernel send buffer of each client's socket (SO_SNDBUF).
        """
        if client_backlog_bytes <= 0 or client_stall_s <= 0 or client_sndbuf_bytes <= 0:
            raise ValueError("client_backlog_bytes, client_stall_s and client_sndbuf_bytes must be > 0")
        self.client_backlog_bytes = client_backlog_bytes
        self.client_stall_s = client_stall_s
        self.client_sndbuf_bytes = client_sndbuf_bytes
        if isinstance(bus, str):
            from minitaur_hil.can.spec import open_bus

            self.bus = open_bus(bus)
            self._owns_bus = True
        else:
            self.bus = bus
            self._owns_bus = False
        self.host = host
        self._requested_port = port
        self.port = 0
        self.counters = ServerCounters()
        self._clients: list[_Client] = []
        self._clients_lock = threading.Lock()
        self._listener: socket.socket | None = None
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self._closed = False

    @property
    def spec(self) -> str:
        """The bus spec a client passes to ``open_bus``."""
        return f"socketcand:{self.host}:{self.port}"

    def start(self) -> Self:
        if self._listener is not None:
            return self
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind((self.host, self._requested_port))
        listener.listen(8)
        listener.settimeout(0.2)
        self._listener = listener
        self.port = listener.getsockname()[1]
        for target, name in ((self._accept_loop, "socketcand-accept"), (self._bus_loop, "socketcand-bus")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self

    # -- threads ------------------------------------------------------------------------------------------

    def _accept_loop(self) -> None:
        assert self._listener is not None
        while not self._stop.is_set():
            try:
                sock, addr = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.client_sndbuf_bytes)
            peer = f"{addr[0]}:{addr[1]}"
            client = _Client(
                sock,
                peer,
                max_backlog=self.client_backlog_bytes,
                stall_s=self.client_stall_s,
                on_drop=functools.partial(self._dropped, peer),
            )
            client.writer.start()
            self.counters.clients += 1
            t = threading.Thread(
                target=self._client_loop, args=(client,), name="socketcand-client", daemon=True
            )
            t.start()
            self._threads.append(t)

    def _client_loop(self, client: _Client) -> None:
        if not client.send_text("< hi >"):
            client.sock.close()
            return
        with self._clients_lock:
            self._clients.append(client)
        buf = ""
        try:
            while not self._stop.is_set() and client.alive:
                try:
                    chunk = client.sock.recv(4096)
                except OSError:
                    break
                if not chunk:
                    break
                buf += chunk.decode("ascii", errors="replace")
                buf = self._consume(client, buf)
        finally:
            client.close()
            with self._clients_lock:
                if client in self._clients:
                    self._clients.remove(client)
            client.writer.join(timeout=1.0)
            client.sock.close()

    def _dropped(self, peer: str, reason: str) -> None:
        self.counters.dropped_clients += 1
        log.warning(
            "socketcand server: dropped client %s: %s (a slow client never holds up the bus)", peer, reason
        )

    def _consume(self, client: _Client, buf: str) -> str:
        while True:
            start = buf.find("<")
            if start < 0:
                if buf.strip():
                    self.counters.malformed += 1
                return ""
            end = buf.find(">", start)
            if end < 0:
                if len(buf) - start > _MAX_PENDING:
                    self.counters.malformed += 1
                    return ""
                return buf[start:]
            if buf[:start].strip():
                self.counters.malformed += 1
            self._command(client, buf[start + 1 : end].strip())
            buf = buf[end + 1 :]

    def _command(self, client: _Client, body: str) -> None:
        if body.startswith("send "):
            msg = parse_send(body)
            if msg is None or not client.raw:
                self.counters.malformed += 1
                return
            self.counters.from_clients += 1
            try:
                self.bus.send(msg)
            except (can.CanError, OSError) as exc:
                self.counters.send_errors += 1
                log.warning("socketcand server: bus send failed: %s", exc)
            msg.timestamp = time.time()
            self._fan_out(format_frame(msg), exclude=client)
        elif body.startswith("open "):
            client.send_text("< ok >")
        elif body == "rawmode":
            client.raw = True
            client.send_text("< ok >")
        else:
            self.counters.unknown_commands += 1
            log.debug("socketcand server: unsupported command %r from %s", body, client.peer)

    def _bus_loop(self) -> None:
        recv = self.bus.recv
        while not self._stop.is_set():
            try:
                msg = recv(timeout=0.1)
                if msg is None:
                    continue
                texts = [format_frame(msg)]
                while len(texts) < 64 and (more := recv(timeout=0.0)) is not None:
                    texts.append(format_frame(more))
            except (can.CanError, OSError, ValueError) as exc:
                if self._stop.is_set():
                    return
                self.counters.bus_errors += 1
                if self.counters.bus_errors <= 3 or self.counters.bus_errors % 1000 == 0:
                    log.warning(
                        "socketcand server: bus receive failed (%d so far): %s", self.counters.bus_errors, exc
                    )
                self._stop.wait(0.05)
                continue
            self._fan_out("".join(texts), exclude=None, frames=len(texts))

    def _fan_out(self, text: str, exclude: _Client | None, frames: int = 1) -> None:
        with self._clients_lock:
            targets = [c for c in self._clients if c is not exclude and c.raw and c.alive]
        for c in targets:
            if c.send_text(text):
                self.counters.to_clients += frames

    # -- lifecycle ----------------------------------------------------------------------------------------

    def close(self) -> None:
        """Disconnect clients, stop the threads, shut the bus down if the server opened it. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._listener is not None:
            self._listener.close()
        with self._clients_lock:
            clients = list(self._clients)
        for c in clients:
            c.close()
        for t in self._threads:
            t.join(timeout=1.0)
        if self._owns_bus:
            self.bus.shutdown()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
