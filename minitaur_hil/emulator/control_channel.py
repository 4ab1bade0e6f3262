"""The emulator-only control channel: reset, push, faults and status from another process.

It is deliberately **not** on the CAN bus: a frame that resets or pushes the robot must never be able to
appear on a real robot's bus, so scenario control travels over its own TCP connection on loopback, one JSON
object per line (UTF-8, at most 64 KiB). In-process code calls the ``Emulator`` methods directly instead.

Requests and answers::

    {"op": "reset"}                                                   -> {"ok": true}
    {"op": "push", "force_n": 220, "duration_s": 0.5, "direction": "left"}   (or [x, y, z])
    {"op": "fault", "knob": "drop_replies", "value": 3, "motor": "FL-L"}     (motor optional: all)
    {"op": "clear_faults"}
    {"op": "status"}                                                  -> {"ok": true, "result": {...}}
    anything wrong                                                    -> {"ok": false, "error": "..."}

Every request is untrusted: a number that is not finite (JSON's ``NaN``, ``Infinity``, ``1e999``) in any field
is refused naming the field, as is nesting deeper than a request ever needs; at most ``max_connections`` are
served at once (the next one is told so and closed), and a connection idle for ``idle_timeout_s`` is closed.
"""

from __future__ import annotations

import json
import logging
import math
import socket
import threading
import time
from typing import TYPE_CHECKING, Any, Self

if TYPE_CHECKING:
    from minitaur_hil.emulator.emulator import Emulator

log = logging.getLogger(__name__)

_MAX_LINE = 65536
#: Arrays and objects inside one another in a request: the deepest real one is 2 (push's direction).
MAX_DEPTH = 8
MAX_CONNECTIONS = 8
IDLE_TIMEOUT_S = 300.0


class ControlError(RuntimeError):
    """The emulator refused a request (the message is its reason) or could not be reached."""


class ControlServer:
    """Serve one ``Emulator`` on ``host:port`` (loopback by default; port 0 picks a free one).

    :param max_connections: connections served at once; one more is answered with an error and closed.
    :param idle_timeout_s: a connection that sends nothing for this long is closed (it holds a thread).
    """

    def __init__(
        self,
        emulator: Emulator,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        max_connections: int = MAX_CONNECTIONS,
        idle_timeout_s: float = IDLE_TIMEOUT_S,
    ) -> None:
        if max_connections < 1 or not idle_timeout_s > 0.0:
            raise ValueError("max_connections must be ≥ 1 and idle_timeout_s > 0")
        self._emulator = emulator
        self._requested = (host, port)
        self.max_connections = max_connections
        self.idle_timeout_s = idle_timeout_s
        self._sock: socket.socket | None = None
        self._stop = threading.Event()
        self._accept_thread: threading.Thread | None = None
        self._connections: set[threading.Thread] = set()
        self._connections_lock = threading.Lock()
        self.requests = 0
        self.refused_connections = 0
        self.idle_closed = 0

    @property
    def address(self) -> tuple[str, int]:
        if self._sock is None:
            raise RuntimeError("control server not started")
        host, port = self._sock.getsockname()[:2]
        return str(host), int(port)

    def start(self) -> Self:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(self._requested)
        sock.listen(4)
        sock.settimeout(0.2)
        self._sock = sock
        t = threading.Thread(target=self._accept_loop, name="emulator-control", daemon=True)
        t.start()
        self._accept_thread = t
        return self

    @property
    def connections(self) -> int:
        """Connections being served now."""
        with self._connections_lock:
            return len(self._connections)

    def close(self) -> None:
        self._stop.set()
        with self._connections_lock:
            threads = list(self._connections)
        if self._accept_thread is not None:
            threads.append(self._accept_thread)
        for t in threads:
            t.join(timeout=2.0)
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _accept_loop(self) -> None:
        assert self._sock is not None
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except (TimeoutError, OSError):
                continue
            conn.settimeout(0.2)
            with self._connections_lock:
                full = len(self._connections) >= self.max_connections
                if not full:
                    t = threading.Thread(
                        target=self._serve, args=(conn,), name="emulator-control-conn", daemon=True
                    )
                    self._connections.add(t)
                    t.start()
            if full:
                self.refused_connections += 1
                self._say_and_close(
                    conn, f"too many control connections ({self.max_connections} open): close one, then retry"
                )

    @staticmethod
    def _say_and_close(conn: socket.socket, error: str) -> None:
        with conn:
            try:
                conn.sendall(json.dumps({"ok": False, "error": error}).encode() + b"\n")
            except OSError:
                pass

    def _serve(self, conn: socket.socket) -> None:
        try:
            self._serve_lines(conn)
        finally:
            with self._connections_lock:
                self._connections.discard(threading.current_thread())

    def _serve_lines(self, conn: socket.socket) -> None:
        buf = b""
        last_heard = time.monotonic()
        with conn:
            while not self._stop.is_set():
                try:
                    chunk = conn.recv(4096)
                except TimeoutError:
                    if time.monotonic() - last_heard > self.idle_timeout_s:
                        self.idle_closed += 1
                        self._say_and_close(conn, f"idle for {self.idle_timeout_s:g} s: connection closed")
                        return
                    continue
                except OSError:
                    return
                if not chunk:
                    return
                last_heard = time.monotonic()
                buf += chunk
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    answer = self.handle_line(line)
                    try:
                        conn.sendall(json.dumps(answer).encode() + b"\n")
                    except OSError:
                        return
                if len(buf) > _MAX_LINE:
                    self._say_and_close(conn, f"request too long (a line holds at most {_MAX_LINE} bytes)")
                    return

    def handle_line(self, line: bytes) -> dict[str, Any]:
        """Decode and execute one request; never raises."""
        self.requests += 1
        try:
            try:
                request = json.loads(line)
            except RecursionError:
                raise ValueError(f"a request nests arrays or objects at most {MAX_DEPTH} deep") from None
            if not isinstance(request, dict):
                raise TypeError("a request is a JSON object")
            _check_numbers(request)
            return {"ok": True, "result": self._execute(request)}
        except (ValueError, TypeError, KeyError) as exc:
            return {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
        except Exception as exc:  # the channel must survive whatever a request triggers
            log.exception("emulator control request failed")
            return {"ok": False, "error": f"{type(exc).__name__}: {exc}"}

    def _execute(self, r: dict[str, Any]) -> Any:
        emu, op = self._emulator, r.get("op")
        if op == "reset":
            emu.reset()
            return None
        if op == "push":
            direction = r.get("direction", "left")
            if isinstance(direction, list):
                direction = (float(direction[0]), float(direction[1]), float(direction[2]))
            emu.push(float(r["force_n"]), float(r["duration_s"]), direction)
            return None
        if op == "fault":
            emu.set_fault(str(r["knob"]), r.get("value"), r.get("motor"))
            return None
        if op == "clear_faults":
            emu.clear_faults()
            return None
        if op == "status":
            return emu.status()
        raise ValueError(f"unknown op {op!r}; ops: reset, push, fault, clear_faults, status")


def _check_numbers(request: dict[str, Any]) -> None:
    """Raise ValueError naming the first field that holds a number that is not finite, or that nests deeper
    than :data:`MAX_DEPTH` (iteratively: a deep request must not exhaust the stack here either)."""
    stack: list[tuple[str, Any, int]] = [(str(k), v, 1) for k, v in request.items()]
    while stack:
        path, value, depth = stack.pop()
        if isinstance(value, bool) or value is None or isinstance(value, str):
            continue
        if isinstance(value, int | float):
            try:
                finite = math.isfinite(value)
            except OverflowError:  # an int beyond any float
                finite = False
            if not finite:
                raise ValueError(f"{path[:100]} must be a finite number, got {repr(value)[:40]}")
            continue
        if depth >= MAX_DEPTH:
            raise ValueError(
                f"a request nests arrays or objects at most {MAX_DEPTH} deep ({path[:100]} is deeper)"
            )
        if isinstance(value, list):
            stack.extend((f"{path}[{i}]", v, depth + 1) for i, v in enumerate(value))
        elif isinstance(value, dict):
            stack.extend((f"{path}.{k}", v, depth + 1) for k, v in value.items())


class ControlClient:
    """Talk to a running emulator's control channel (``minitaur-hil emulate`` prints its address)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0, timeout_s: float = 5.0) -> None:
        try:
            self._sock = socket.create_connection((host, port), timeout=timeout_s)
        except OSError as exc:
            raise ControlError(f"no emulator control channel at {host}:{port}: {exc}") from exc
        self._file = self._sock.makefile("rb")

    def request(self, **request: Any) -> Any:
        try:
            self._sock.sendall(json.dumps(request).encode() + b"\n")
            line = self._file.readline(_MAX_LINE)
        except OSError as exc:
            raise ControlError(f"control channel failed: {exc}") from exc
        if not line:
            raise ControlError("the emulator closed the control channel")
        answer = json.loads(line)
        if not answer.get("ok"):
            raise ControlError(str(answer.get("error")))
        return answer.get("result")

    def reset(self) -> None:
        self.request(op="reset")

    def push(self, force_n: float, duration_s: float, direction: str | list[float] = "left") -> None:
        self.request(op="push", force_n=force_n, duration_s=duration_s, direction=direction)

    def set_fault(self, knob: str, value: Any, motor: int | str | None = None) -> None:
        self.request(op="fault", knob=knob, value=value, motor=motor)

    def clear_faults(self) -> None:
        self.request(op="clear_faults")

    def status(self) -> dict[str, Any]:
        result: dict[str, Any] = self.request(op="status")
        return result

    def close(self) -> None:
        self._file.close()
        self._sock.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
