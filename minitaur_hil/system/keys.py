"""CURVE keys for the ZeroMQ links ("ironhouse": every peer authenticated, every byte encrypted).

One key pair for the learner (the server), one per robot and per mocap host (clients). The learner accepts
only clients whose public key sits in its allow-list directory. Secret key files are written mode 0600.
"""

from __future__ import annotations

import ipaddress
import shutil
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit


class CurveKeyError(ValueError):
    """A missing or unreadable key, or CURVE required but not configured."""


@dataclass(frozen=True)
class CurveKeys:
    """Keys a socket needs. ``server_public`` is set on clients; ``allow_dir`` on the server."""

    public: bytes
    secret: bytes
    server_public: bytes | None = None
    allow_dir: Path | None = None


def generate_keypair(directory: Path, name: str) -> tuple[Path, Path]:
    """Write ``name.key`` (public) and ``name.key_secret`` (secret, mode 0600) into ``directory``."""
    import zmq.auth

    directory.mkdir(parents=True, exist_ok=True)
    for suffix in (".key", ".key_secret"):
        if (directory / f"{name}{suffix}").exists():
            raise CurveKeyError(f"{directory / (name + suffix)} exists; refusing to overwrite a key")
    public, secret = zmq.auth.create_certificates(str(directory), name)
    Path(secret).chmod(0o600)
    return Path(public), Path(secret)


def allow_client(allow_dir: Path, public_key_file: Path) -> Path:
    """Copy a client's public key into the learner's allow-list directory."""
    allow_dir.mkdir(parents=True, exist_ok=True)
    target = allow_dir / public_key_file.name
    shutil.copyfile(public_key_file, target)
    return target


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


def is_loopback_endpoint(endpoint: str) -> bool:
    """True for ipc://, inproc:// and tcp:// on a loopback address; a host name other than localhost is not."""
    parts = urlsplit(endpoint)
    if parts.scheme in ("ipc", "inproc"):
        return True
    host = parts.hostname or ""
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
