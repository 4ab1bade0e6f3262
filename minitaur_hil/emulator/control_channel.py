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
"""

from __future__ import annotations

import json
import logging
import socket
import threading
from typing import TYPE_CHECKING, Any, Self

if TYPE_CHECKING:
    from minitaur_hil.emulator.emulator import Emulator

log = logging.getLogger(__name__)

_MAX_LINE = 65536


class ControlError(RuntimeError):
    """The emulator refused a request (the message is its reason) or could not be reached."""


class ControlServer:
    """Serve one ``Emulator`` on ``host:port`` (loopback by default; port 0 picks a free one)."""

    def __init__(self, emulator: Emulator, host: str = "127.0.0.1", port: int = 0) -> None:
        self._emulator = emulator
        self._requested = (host, port)
        self._sock: socket.socket | None = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.requests = 0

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
        self._threads.append(t)
        return self

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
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
            t = threading.Thread(target=self._serve, args=(conn,), name="emulator-control-conn", daemon=True)
            t.start()
            self._threads.append(t)

    def _serve(self, conn: socket.socket) -> None:
        buf = b""
        with conn:
            while not self._stop.is_set():
                try:
                    chunk = conn.recv(4096)
                except TimeoutError:
                    continue
                except OSError:
                    return
                if not chunk:
                    return
                buf += chunk
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    answer = self.handle_line(line)
                    try:
                        conn.sendall(json.dumps(answer).encode() + b"\n")
                    except OSError:
                        return
                if len(buf) > _MAX_LINE:
                    conn.sendall(b'{"ok": false, "error": "request too long"}\n')
                    return

    def handle_line(self, line: bytes) -> dict[str, Any]:
        """Decode and execute one request; never raises."""
        self.requests += 1
        try:
            request = json.loads(line)
            if not isinstance(request, dict):
                raise TypeError("a request is a JSON object")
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
