"""Open a :class:`MocapSource` from a URL (the CLI's and the robot config's way of naming one).

- ``natnet://HOST[:CMDPORT]`` — unicast to a Motive server, command port 1510 by default;
- ``natnet+multicast://GROUP[:DATAPORT]?server=HOST&interface=LOCAL_IP`` — data port 1511 by default;
- ``vicon://[BIND_IP][:PORT]`` — a Vicon UDP object stream arriving on BIND_IP (127.0.0.1 by default),
  port 51001 by default.

NatNet URLs also take ``version=MAJOR.MINOR`` (decode frames with this before/without NAT_SERVERINFO),
``up=y|z`` (Motive's streaming up axis), ``command_port=`` (multicast) and ``data_port=`` (unicast).
Vicon URLs take ``sender=IP`` to accept datagrams from one host only.
"""

from __future__ import annotations

import ipaddress
from urllib.parse import parse_qs, urlsplit

from minitaur_hil.mocap.natnet_client import (
    DEFAULT_COMMAND_PORT,
    DEFAULT_DATA_PORT,
    NatNetClient,
)
from minitaur_hil.mocap.source import MocapSource
from minitaur_hil.mocap.vicon import DEFAULT_VICON_PORT, ViconSource

SCHEMES = ("natnet", "natnet+multicast", "vicon")


class SourceURLError(ValueError):
    """A mocap source URL that cannot be opened (bad scheme, port, option)."""


def _query(query: str, allowed: set[str]) -> dict[str, str]:
    params = parse_qs(query, keep_blank_values=True)
    unknown = set(params) - allowed
    if unknown:
        raise SourceURLError(f"unknown option(s) {sorted(unknown)}; allowed: {sorted(allowed)}")
    return {key: values[-1] for key, values in params.items()}


def _version(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    try:
        major, minor = (int(p) for p in text.split(".")[:2])
    except ValueError:
        raise SourceURLError(f"version must be MAJOR.MINOR (e.g. 4.1), got {text!r}") from None
    if not 3 <= major < 5:
        raise SourceURLError(f"NatNet version {text} not supported (3.0 to 4.x)")
    return major, minor


def _int(text: str, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise SourceURLError(f"{what} must be an integer, got {text!r}") from None
    if not 0 <= value <= 65535:
        raise SourceURLError(f"{what} must be 0..65535, got {value}")
    return value


def _up(text: str | None) -> str:
    if text is None:
        return "y"
    if text not in ("y", "z"):
        raise SourceURLError(f"up must be 'y' or 'z', got {text!r}")
    return text


def open_source(url: str) -> MocapSource:
    """A not-yet-started source for ``url`` (call ``start()`` or use it as a context manager).

    :raises SourceURLError: for an unknown scheme, a bad port or an unknown option.
    """
    parts = urlsplit(url)
    scheme = parts.scheme.lower()
    try:
        port = parts.port
    except ValueError as exc:
        raise SourceURLError(f"bad port in {url!r}: {exc}") from None
    host = parts.hostname
    if scheme == "natnet":
        if not host:
            raise SourceURLError("natnet:// needs a server host, e.g. natnet://192.168.0.106:1510")
        q = _query(parts.query, {"version", "up", "data_port"})
        return NatNetClient(
            host,
            DEFAULT_COMMAND_PORT if port is None else port,
            data_port=_int(q["data_port"], "data_port") if "data_port" in q else None,
            version=_version(q.get("version")),
            up_axis="z" if _up(q.get("up")) == "z" else "y",
        )
    if scheme == "natnet+multicast":
        if not host:
            raise SourceURLError(
                "natnet+multicast:// needs a group, e.g. natnet+multicast://239.255.42.99:1511"
            )
        try:
            is_group = ipaddress.IPv4Address(host).is_multicast
        except ValueError:
            is_group = False
        if not is_group:
            raise SourceURLError(f"{host} is not an IPv4 multicast group (224.0.0.0/4, e.g. 239.255.42.99)")
        q = _query(parts.query, {"server", "interface", "command_port", "version", "up"})
        return NatNetClient(
            q.get("server") or None,
            _int(q["command_port"], "command_port") if "command_port" in q else DEFAULT_COMMAND_PORT,
            multicast_group=host,
            data_port=DEFAULT_DATA_PORT if port is None else port,
            interface=q.get("interface") or None,
            version=_version(q.get("version")),
            up_axis="z" if _up(q.get("up")) == "z" else "y",
        )
    if scheme == "vicon":
        q = _query(parts.query, {"sender"})
        return ViconSource(
            host or "127.0.0.1", DEFAULT_VICON_PORT if port is None else port, sender=q.get("sender")
        )
    raise SourceURLError(f"unknown mocap URL scheme {parts.scheme!r} in {url!r}; expected one of {SCHEMES}")
