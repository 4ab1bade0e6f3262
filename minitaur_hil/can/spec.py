"""One bus-spec string everywhere: ``virtual:NAME``, ``inproc:NAME``, ``socketcan:CHANNEL``,
``socketcand:HOST:PORT[:CHANNEL]``.

Usage::

    from minitaur_hil.can.spec import open_bus, SocketcandServer
    bus = open_bus("virtual:robot")                  # in-process (tests, train's built-in emulator)
    bus = open_bus("inproc:robot")                   # in-process, no per-frame deep copy (benchmarks)
    bus = open_bus("socketcan:can0")                 # the robot; vcan0 for a separate emulator process
    with SocketcandServer("virtual:robot") as srv:   # cross-process without kernel CAN, 127.0.0.1 only
        client = open_bus(f"socketcand:127.0.0.1:{srv.port}")

Every bus is created with ``ignore_config=True``: nothing is read from ``~/.canrc``, ``can.ini`` or
``CAN_*`` environment variables, so the same spec means the same bus on every machine.
"""

from __future__ import annotations

import errno
from dataclasses import dataclass
from typing import Literal

import can

from minitaur_hil.can.socketcand import SocketcandServer

__all__ = ["BusSpec", "BusSpecError", "SocketcandServer", "kernel_has_can", "open_bus", "parse_bus_spec"]

DEFAULT_SOCKETCAND_CHANNEL = "can0"


class BusSpecError(ValueError):
    """A bus spec that cannot be parsed or opened; the message says what to use instead."""


@dataclass(frozen=True)
class BusSpec:
    kind: Literal["virtual", "inproc", "socketcan", "socketcand"]
    channel: str
    host: str = ""
    port: int = 0

    def __str__(self) -> str:
        if self.kind == "socketcand":
            return f"socketcand:{self.host}:{self.port}:{self.channel}"
        return f"{self.kind}:{self.channel}"


def parse_bus_spec(spec: str) -> BusSpec:
    """Parse a bus spec; raise ``BusSpecError`` naming the accepted forms."""
    kind, sep, rest = spec.strip().partition(":")
    forms = "virtual:NAME, inproc:NAME, socketcan:can0, socketcand:127.0.0.1:29536"
    if not sep or not rest:
        raise BusSpecError(f"bad bus spec {spec!r}; expected one of {forms}")
    if kind in ("virtual", "inproc", "socketcan"):
        return BusSpec(kind, rest)  # type: ignore[arg-type]
    if kind == "socketcand":
        parts = rest.split(":")
        usage = f"bad socketcand spec {spec!r}; expected socketcand:HOST:PORT[:CHANNEL]"
        if len(parts) not in (2, 3) or not parts[0]:
            raise BusSpecError(usage)
        try:
            port = int(parts[1])
        except ValueError:
            raise BusSpecError(usage) from None
        if not 0 < port < 65536:
            raise BusSpecError(usage)
        channel = parts[2] if len(parts) == 3 and parts[2] else DEFAULT_SOCKETCAND_CHANNEL
        return BusSpec("socketcand", channel, parts[0], port)
    raise BusSpecError(f"unknown bus kind {kind!r} in {spec!r}; expected one of {forms}")


def kernel_has_can() -> tuple[bool, str]:
    """Whether this kernel offers AF_CAN raw sockets, with the reason when it does not."""
    import socket

    family = getattr(socket, "AF_CAN", None)
    if family is None:
        return False, "this Python has no socket.AF_CAN (not Linux?)"
    try:
        sock = socket.socket(family, socket.SOCK_RAW, getattr(socket, "CAN_RAW", 1))
    except OSError as exc:
        return False, f"the kernel refuses AF_CAN sockets ({exc.strerror}); load the can/vcan modules"
    sock.close()
    return True, "AF_CAN available"


def open_bus(spec: str, *, receive_own_messages: bool = False) -> can.BusABC:
    """Open the python-can bus named by ``spec`` (every parameter explicit, no config files)."""
    s = parse_bus_spec(spec)
    if s.kind == "virtual":
        return can.Bus(
            interface="virtual",
            channel=s.channel,
            ignore_config=True,
            receive_own_messages=receive_own_messages,
        )
    if s.kind == "inproc":
        from minitaur_hil.can.inproc import InProcessBus

        return InProcessBus(s.channel, receive_own_messages=receive_own_messages)
    if s.kind == "socketcan":
        try:
            return can.Bus(
                interface="socketcan",
                channel=s.channel,
                ignore_config=True,
                receive_own_messages=receive_own_messages,
            )
        except OSError as exc:
            if exc.errno == errno.EAFNOSUPPORT:
                raise BusSpecError(
                    f"{spec}: this kernel has no SocketCAN support (AF_CAN: {exc.strerror}). Use "
                    "'virtual:NAME' in one process, or 'socketcand:127.0.0.1:PORT' against "
                    "'minitaur-hil emulate' / SocketcandServer across processes."
                ) from exc
            if exc.errno in (errno.ENODEV, errno.ENXIO):
                raise BusSpecError(
                    f"{spec}: no CAN interface {s.channel!r}. For a virtual one (root): modprobe vcan; "
                    f"ip link add dev {s.channel} type vcan; ip link set up {s.channel}"
                ) from exc
            raise
    # Our own client, not python-can's: it parses the server's frames with the strict grammar of
    # socketcand.py and survives a malformed one (socketcand_client.py says why).
    from minitaur_hil.can.socketcand_client import SocketcandBus

    try:
        return SocketcandBus(s.host, s.port, s.channel)
    except (OSError, can.CanError) as exc:
        raise BusSpecError(f"{spec}: cannot reach a socketcand server at {s.host}:{s.port}: {exc}") from exc
