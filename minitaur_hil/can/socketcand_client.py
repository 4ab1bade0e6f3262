"""A socketcand client (rawmode) as a python-can bus, parsing what the server sends with the same strict grammar
as our server (:mod:`minitaur_hil.can.socketcand`).

python-can's own client reads ``int(ID, 16)``, so a server's ``< frame -5 .. >`` became id -5 and
``< frame 0x123 .. >`` an extended frame; and one unparsable message stayed at the head of its buffer, making
every later ``recv`` fail. Here a malformed message is counted (``malformed``), logged now and then, and
skipped; the connection goes on. Only a broken or closed connection raises (``can.CanError``).

Usage::

    bus = SocketcandBus("127.0.0.1", 29536)        # what open_bus("socketcand:127.0.0.1:29536") returns
"""

from __future__ import annotations

import collections
import logging
import select
import socket
import struct
import time
from typing import Any

import can

from minitaur_hil.can.socketcand import format_send, parse_frame

__all__ = ["SocketcandBus"]

log = logging.getLogger(__name__)

#: Characters of an unterminated message before it is discarded (the longest valid one has 51).
MAX_PENDING = 4096
#: A server that takes no frame for this long has stalled: the send fails instead of blocking the robot.
SEND_TIMEOUT_S = 1.0
_LOG_EVERY = 1000  # malformed messages: the first few are logged, then one in this many


class SocketcandBus(can.BusABC):  # type: ignore[misc]
    """One TCP connection to a socketcand server in rawmode on ``channel``.

    :raises OSError: the server cannot be reached within ``timeout_s``.
    :raises can.CanError: the server did not greet and confirm ``open`` and ``rawmode`` within ``timeout_s``.
    """

    def __init__(
        self,
        host: str,
        port: int,
        channel: str = "can0",
        *,
        timeout_s: float = 2.0,
        send_timeout_s: float = SEND_TIMEOUT_S,
        can_filters: Any = None,
        **kwargs: Any,
    ) -> None:
        self._sock = socket.create_connection((host, port), timeout=timeout_s)
        self._buf = ""
        self._received: collections.deque[can.Message] = collections.deque()
        self.malformed = 0
        self._channel = channel
        self._send_timeout_s = send_timeout_s
        self.channel_info = f"socketcand {channel} at {host}:{port}"
        try:
            self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            deadline = time.monotonic() + timeout_s
            self._expect("hi", deadline)
            self._sock.sendall(f"< open {channel} >".encode("ascii"))
            self._expect("ok", deadline)
            self._sock.sendall(b"< rawmode >")
            self._expect("ok", deadline)
            # Blocking from here on, the send bounded by the kernel (SO_SNDTIMEO): a Python-level timeout
            # would poll before every send and recv, and each poll hands the GIL to another thread.
            self._sock.settimeout(None)
            whole = int(send_timeout_s)
            self._sock.setsockopt(
                socket.SOL_SOCKET,
                socket.SO_SNDTIMEO,
                struct.pack("ll", whole, int((send_timeout_s - whole) * 1e6)),
            )
        except BaseException:
            self._sock.close()
            raise
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    def _expect(self, word: str, deadline: float) -> None:
        """Read up to the next whole message; it must be ``< word >``."""
        while (end := self._buf.find(">")) < 0:
            remaining = deadline - time.monotonic()
            if remaining <= 0 or not select.select([self._sock], [], [], remaining)[0]:
                raise can.CanError(f"{self.channel_info}: no '< {word} >' from the server in time")
            self._read()
        start = self._buf.find("<")
        body = self._buf[start + 1 : end].strip() if 0 <= start < end else self._buf[:end]
        self._buf = self._buf[end + 1 :]
        if body != word:
            raise can.CanError(f"{self.channel_info}: expected '< {word} >', got {body[:80]!r}")

    def _read(self) -> None:
        try:
            chunk = self._sock.recv(65536)
        except OSError as exc:
            raise can.CanError(f"{self.channel_info}: receive failed: {exc}") from exc
        if not chunk:
            raise can.CanError(f"{self.channel_info}: the server closed the connection")
        if hasattr(socket, "TCP_QUICKACK"):  # ack at once: the server's next frame must not wait for it
            self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_QUICKACK, 1)
        self._buf += chunk.decode("ascii", errors="replace")

    def _consume(self) -> None:
        """Move every whole message from the buffer to the received frames; count the malformed."""
        buf = self._buf
        while True:
            start = buf.find("<")
            if start < 0:
                if buf.strip():
                    self._bad("text outside < >", buf)
                buf = ""
                break
            end = buf.find(">", start)
            if end < 0:
                if len(buf) - start > MAX_PENDING:
                    self._bad("an unterminated message", buf[start:])
                    buf = ""
                else:
                    buf = buf[start:]
                break
            if buf[:start].strip():
                self._bad("text outside < >", buf[:start])
            body = buf[start + 1 : end].strip()
            buf = buf[end + 1 :]
            msg = parse_frame(body)
            if msg is not None:
                msg.channel = self._channel
                self._received.append(msg)
            elif body != "ok":  # socketcand confirms some commands with < ok >: not a frame, not an error
                self._bad("a malformed message", body)
        self._buf = buf

    def _bad(self, what: str, text: str) -> None:
        self.malformed += 1
        if self.malformed <= 3 or self.malformed % _LOG_EVERY == 0:
            log.warning("%s: %s dropped (%d so far): %r", self.channel_info, what, self.malformed, text[:80])

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if not self._received:
            if self._buf:
                self._consume()  # what the handshake read past its last '< ok >'
            if not self._received and select.select([self._sock], [], [], timeout)[0]:
                self._read()
                self._consume()
        return (self._received.popleft() if self._received else None), False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send one data frame. :raises ValueError: a frame rawmode cannot carry or an id out of range;
        :raises can.CanError: the connection failed or the server took nothing for ``send_timeout_s`` (a frame
            cut short by it reaches the server as one malformed message, which the server drops)."""
        text = format_send(msg)
        try:
            self._sock.sendall(text.encode("ascii"))
        except BlockingIOError as exc:  # SO_SNDTIMEO ran out
            raise can.CanError(
                f"{self.channel_info}: send failed: the server took nothing for {self._send_timeout_s:g} s"
            ) from exc
        except OSError as exc:
            raise can.CanError(f"{self.channel_info}: send failed: {exc}") from exc

    def shutdown(self) -> None:
        super().shutdown()
        self._sock.close()
