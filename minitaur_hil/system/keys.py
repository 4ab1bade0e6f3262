"""CURVE keys for the ZeroMQ links ("ironhouse": every peer authenticated, every byte encrypted).

One key pair for the learner (the server), one per robot and per mocap host (clients). The learner accepts
only clients whose public key sits in its allow-list directory. Secret key files are created mode 0600 (never
readable by others, not even for a moment), and a secret key is never copied into an allow-list.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import re
from dataclasses import dataclass
from pathlib import Path

from minitaur_hil.durable import copy_atomic


class CurveKeyError(ValueError):
    """A missing or unreadable key, or CURVE required but not configured."""


class EndpointError(ValueError):
    """A learner host or port that does not make a plain ``tcp://HOST:PORT`` endpoint."""


@dataclass(frozen=True)
class CurveKeys:
    """Keys a socket needs. ``server_public`` is set on clients; ``allow_dir`` on the server."""

    public: bytes
    secret: bytes
    server_public: bytes | None = None
    allow_dir: Path | None = None


_KEY_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
_BANNER = """#   ****  Generated on {now} by minitaur-hil keys generate  ****
#   ZeroMQ CURVE {kind} Certificate
#   {advice}

metadata
curve
"""


def _create_key_file(path: Path, text: str, mode: int) -> None:
    """Create ``path`` with ``mode`` from the start (O_EXCL: never over an existing file), then write it."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    except FileExistsError as exc:
        raise CurveKeyError(f"{path} exists; refusing to overwrite a key") from exc
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
    except BaseException:
        path.unlink(missing_ok=True)
        raise


def generate_keypair(directory: Path, name: str) -> tuple[Path, Path]:
    """Write ``name.key`` (public) and ``name.key_secret`` (secret, created mode 0600) into ``directory``
    (in the format of ``zmq.auth``'s certificates, which the learner's authenticator reads)."""
    import zmq

    if not _KEY_NAME.fullmatch(name):
        raise CurveKeyError(f"key name {name!r} must be 1-64 characters of A-Z a-z 0-9 _ . -")
    directory.mkdir(parents=True, exist_ok=True)
    public_file, secret_file = directory / f"{name}.key", directory / f"{name}.key_secret"
    for path in (public_file, secret_file):
        if path.exists():
            raise CurveKeyError(f"{path} exists; refusing to overwrite a key")
    public, secret = (k.decode("ascii") for k in zmq.curve_keypair())
    now = datetime.datetime.now().isoformat(timespec="seconds")
    _create_key_file(
        secret_file,
        _BANNER.format(now=now, kind="**Secret**", advice="Never give this file away nor loosen its mode.")
        + f'    public-key = "{public}"\n    secret-key = "{secret}"\n',
        0o600,
    )
    try:
        _create_key_file(
            public_file,
            _BANNER.format(
                now=now, kind="Public", advice="Give this file to the hosts that talk to this one."
            )
            + f'    public-key = "{public}"\n',
            0o644,
        )
    except BaseException:
        secret_file.unlink(missing_ok=True)  # a pair or nothing
        raise
    return public_file, secret_file


def allow_client(allow_dir: Path, public_key_file: Path) -> Path:
    """Copy a client's public key into the learner's allow-list directory.

    :raises CurveKeyError: for a file that is not a public key, or one that holds a secret key.
    """
    import zmq.auth

    try:
        public, secret = zmq.auth.load_certificate(str(public_key_file))
    except (OSError, ValueError) as exc:
        raise CurveKeyError(f"cannot read public key from {public_key_file}: {exc}") from exc
    if secret is not None:
        raise CurveKeyError(
            f"{public_key_file} holds a secret key: allow the public NAME.key instead, and keep the "
            "secret on its own host"
        )
    if not public:
        raise CurveKeyError(f"{public_key_file} holds no public key")
    allow_dir.mkdir(parents=True, exist_ok=True)
    target = allow_dir / public_key_file.name
    if not target.name.endswith(".key"):
        target = target.with_name(target.name + ".key")  # the authenticator reads *.key only
    return copy_atomic(public_key_file, target, mode=0o644)


def load_keypair(secret_file: Path) -> tuple[bytes, bytes]:
    import zmq.auth

    try:
        public, secret = zmq.auth.load_certificate(str(secret_file))
    except (OSError, ValueError) as exc:
        raise CurveKeyError(f"cannot read key pair from {secret_file}: {exc}") from exc
    if secret is None:
        raise CurveKeyError(f"{secret_file} holds no secret key (pass the .key_secret file)")
    mode = secret_file.stat().st_mode & 0o077
    if mode:
        raise CurveKeyError(f"{secret_file} is readable by others (mode {oct(mode)}); chmod 600 it")
    return public, secret


def load_public_key(public_file: Path) -> bytes:
    import zmq.auth

    try:
        public, _ = zmq.auth.load_certificate(str(public_file))
    except (OSError, ValueError) as exc:
        raise CurveKeyError(f"cannot read public key from {public_file}: {exc}") from exc
    return public


_HOST_LABEL = re.compile(r"(?!-)[A-Za-z0-9-]{1,63}(?<!-)")
# Exactly tcp://HOST:PORT: libzmq reads more into an endpoint (a source address before ';', an interface),
# so anything else is not taken for loopback.
_TCP_ENDPOINT = re.compile(r"tcp://(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.-]+):([0-9]{1,5})")


def check_host(host: str) -> str:
    """``host`` as it goes into a tcp endpoint: an IPv4 or IPv6 address (IPv6 in brackets) or a host name.

    :raises EndpointError: for anything else (a port, a ``;``, a path, a URL fragment).
    """
    bare = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    try:
        address = ipaddress.ip_address(bare)
    except ValueError:
        pass
    else:
        if address.version == 6:
            if "%" in bare:
                raise EndpointError(f"learner host {host!r}: an IPv6 address with a zone is not supported")
            return f"[{bare}]"
        return bare
    name = host.removesuffix(".")
    if 0 < len(name) <= 253 and all(_HOST_LABEL.fullmatch(label) for label in name.split(".")):
        return name
    raise EndpointError(f"learner host {host[:80]!r} is neither an IP address nor a host name")


def tcp_endpoint(host: str, port: int) -> str:
    if not 1 <= port <= 65535:
        raise EndpointError(f"port {port} is not in 1-65535")
    return f"tcp://{check_host(host)}:{port}"


def is_loopback_endpoint(endpoint: str) -> bool:
    """True for ipc://, inproc:// and tcp://HOST:PORT on a loopback address (or localhost); anything else,
    a host name other than localhost included, is not."""
    if endpoint.startswith(("ipc://", "inproc://")):
        return True
    match = _TCP_ENDPOINT.fullmatch(endpoint)
    if match is None:
        return False
    host = match.group(1).strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def require_curve_off_loopback(endpoint: str, keys: CurveKeys | None) -> None:
    if keys is None and not is_loopback_endpoint(endpoint):
        raise CurveKeyError(
            f"{endpoint} is not a loopback address: CURVE keys are required "
            "(see `minitaur-hil keys generate`)"
        )
