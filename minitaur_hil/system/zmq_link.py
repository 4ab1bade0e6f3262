"""ZeroMQ links between the jobs. The learner binds (here); collectors and mocap hosts connect
(:mod:`minitaur_hil.system.zmq_clients`).

| link | sockets | rule |
|---|---|---|
| episodes, collector -> learner | DEALER -> ROUTER | handshake first (protocol version + config hash); every episode is spooled on disk before it is sent and deleted only when the learner acks it; the learner drops duplicates by (collector id, seq) |
| weights, learner -> collectors | PUB -> SUB (CONFLATE) | latest only; applied by the collector between episodes |
| poses, mocap job -> learner | PUSH (connects) -> PULL (binds) | every pose, on the common clock; dropped (counted) when the learner is away |

Nothing here ever blocks the caller for longer than the timeout it passes: sends use NOBLOCK with IMMEDIATE,
so a collector whose learner is away keeps spooling. Any endpoint off loopback needs CURVE keys.

What arrives at the learner is untrusted: every message is bounded in size (``zmq.MAXMSGSIZE``: a larger one
disconnects its peer before it is read), checked completely, and counted and dropped when malformed; none can
stop the learner. A malformed message on the episode link is answered with a refusal that says what was wrong
(a collector raises it as :class:`LinkRefusedError`), so a collector with a bug stops with the reason instead
of re-sending an episode that can never be acknowledged. A collector's id is bound to its connection (and with CURVE to its public key), so no peer
can store episodes, or sequence numbers, under another collector's id.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Self

import zmq

from minitaur_hil.durable import write_atomic
from minitaur_hil.system.keys import CurveKeys, EndpointError, require_curve_off_loopback, tcp_endpoint
from minitaur_hil.system.spool import CollectorIdError, check_collector_id
from minitaur_hil.system.wire import MAX_MESSAGE_BYTES, PROTOCOL_VERSION, WireError, pack, unpack

__all__ = ["COLLECTOR_KEYS_FILE", "EndpointError", "LearnerEndpoints", "LearnerServer", "LinkRefusedError"]

log = logging.getLogger(__name__)


class LinkRefusedError(RuntimeError):
    """The learner refused this peer (another protocol version or config hash, or an id not its own)."""


# The learner's record of which CURVE key each collector id belongs to (in the run directory).
COLLECTOR_KEYS_FILE = "collector_keys.json"
MAX_POSE_BYTES = 64 * 1024  # a pose is a few hundred bytes
MAX_HELLO_PEERS = 1024  # connections remembered after their handshake (the oldest is forgotten first)
MAX_REFUSALS_KEPT = 100
MAX_REASON_CHARS = 500  # of a malformed message's refusal: the reason, not an echo of the message
LOG_EVERY_S = 5.0  # at most one line per kind of bad message this often (the rest are counted)


@dataclass(frozen=True)
class LearnerEndpoints:
    episodes: str = "tcp://127.0.0.1:5555"
    weights: str = "tcp://127.0.0.1:5556"
    poses: str = "tcp://127.0.0.1:5557"

    @classmethod
    def on_host(cls, host: str, base_port: int = 5555) -> LearnerEndpoints:
        """The three tcp endpoints on ``host`` (an IP address or a host name, nothing else).

        :raises EndpointError: for another host, or ports outside 1-65535.
        """
        if not 1 <= base_port <= 65533:
            raise EndpointError(f"--port {base_port}: the three ports PORT..PORT+2 must lie in 1-65535")
        return cls(*(tcp_endpoint(host, base_port + i) for i in range(3)))

    def all(self) -> tuple[str, str, str]:
        return (self.episodes, self.weights, self.poses)


HEARTBEAT_IVL_MS = 1000
HEARTBEAT_TIMEOUT_MS = 5000


def _apply_heartbeats(sock: zmq.Socket[bytes]) -> None:
    """ZMTP heartbeats: a peer silent for HEARTBEAT_TIMEOUT_MS is dropped, so a dead link is noticed."""
    sock.heartbeat_ivl = HEARTBEAT_IVL_MS
    sock.heartbeat_timeout = HEARTBEAT_TIMEOUT_MS
    sock.heartbeat_ttl = HEARTBEAT_TIMEOUT_MS


def _apply_server_curve(sock: zmq.Socket[bytes], keys: CurveKeys | None) -> None:
    if keys is None:
        return
    sock.curve_secretkey = keys.secret
    sock.curve_publickey = keys.public
    sock.curve_server = True


def _apply_client_curve(sock: zmq.Socket[bytes], keys: CurveKeys | None) -> None:
    if keys is None:
        return
    if keys.server_public is None:
        raise ValueError("a CURVE client needs the learner's public key")
    sock.curve_secretkey = keys.secret
    sock.curve_publickey = keys.public
    sock.curve_serverkey = keys.server_public


@dataclass
class LearnerLinkStats:
    episodes_accepted: int = 0
    duplicates: int = 0
    refused_peers: int = 0
    malformed: int = 0
    auth_failures: int = 0
    takeovers: int = 0
    poses: int = 0
    weights_published: int = 0
    not_stored: int = 0  # well-formed episodes the learner could not store (not acknowledged)
    spoofed: int = 0  # hellos and episodes naming a collector id that is not the connection's own
    handler_errors: int = 0  # messages whose handling failed unexpectedly (dropped, logged with a traceback)
    refused_messages: int = 0  # malformed messages on the episode link, each answered with its reason
    refusals: list[str] = field(default_factory=list)


def _shown(value: object, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


class _Throttle:
    """Log lines of one kind at most every ``every_s``; says how many were held back in between."""

    def __init__(self, every_s: float = LOG_EVERY_S) -> None:
        self.every_s = every_s
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}

    def __call__(self, kind: str, level: int, message: str, *args: object, exc_info: bool = False) -> None:
        now = time.monotonic()
        if now - self._last.get(kind, -1e9) < self.every_s:
            self._held[kind] = self._held.get(kind, 0) + 1
            return
        self._last[kind] = now
        held = self._held.pop(kind, 0)
        suffix = f" ({held} more like it since the last such line)" if held else ""
        log.log(level, message + suffix, *args, exc_info=exc_info)


def _load_bindings(path: Path | None) -> dict[str, str]:
    if path is None or not path.exists():
        return {}
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(raw, dict) or not all(
            isinstance(k, str) and isinstance(v, str) for k, v in raw.items()
        ):
            raise ValueError("not a map of collector ids to keys")
    except (OSError, ValueError) as exc:
        raise ValueError(
            f"{path} is damaged ({exc}): it binds each collector id to its CURVE key; move it away and every "
            "collector binds its id again at its next connection"
        ) from exc
    return dict(raw)


class LearnerServer:
    """The learner's side: accepts handshakes and episodes, publishes weights, collects poses.

    A collector's id is bound to its connection: the hello must come from the connection named by that id
    (the DEALER's routing id), every episode on it must carry that id, and with CURVE the id belongs to the
    first public key that said hello with it (kept in ``bindings_file``), so no other key can store under it.
    Any malformed message is counted, dropped and, on the episode link, answered with a refusal that names
    what was wrong (with the episode's seq where it has one); none can stop the server.

    :param on_episode: called with (collector_id, seq, envelope) for every episode from a peer that passed
        the handshake; returns True when the episode was stored (then it is acked) or was a duplicate, False
        when it could not be stored (not acked: the collector re-sends it); raises ``WireError`` (or
        ``ValueError``) for a malformed one.
    :param on_pose: called with each pose envelope from a mocap job; raises ``WireError`` for a malformed one.
    :param max_message_bytes: the largest message the episode link takes (``zmq.MAXMSGSIZE``): the peer of a
        larger one is disconnected before the message is read into memory.
    :param bindings_file: where the collector id to CURVE key bindings are kept (with ``keys`` only).
    """

    def __init__(
        self,
        endpoints: LearnerEndpoints,
        cfg_hash: str,
        on_episode: Callable[[str, int, dict[str, Any]], bool],
        on_pose: Callable[[dict[str, Any]], None] | None = None,
        keys: CurveKeys | None = None,
        max_message_bytes: int = MAX_MESSAGE_BYTES,
        bindings_file: Path | None = None,
    ) -> None:
        for endpoint in endpoints.all():
            require_curve_off_loopback(endpoint, keys)
        self.cfg_hash = cfg_hash
        self.stats = LearnerLinkStats()
        self._on_episode = on_episode
        self._on_pose = on_pose
        self._curve = keys is not None
        self._bindings_file = bindings_file
        self._owners: dict[str, str] = _load_bindings(bindings_file)
        self._throttle = _Throttle()
        self._ctx = zmq.Context()
        self._auth: Any = None
        if keys is not None:
            from zmq.auth.thread import ThreadAuthenticator

            if keys.allow_dir is None:
                raise ValueError("a CURVE learner needs an allow-list directory of client public keys")
            self._auth = ThreadAuthenticator(self._ctx, log=log)
            self._auth.start()
            self._auth.configure_curve(domain="*", location=str(keys.allow_dir))
        self._router = self._ctx.socket(zmq.ROUTER)
        self._router.linger = 0
        self._router.router_mandatory = False
        # A collector restarted after a power cut reconnects under its id while the learner still holds the
        # dead, half-open connection: hand the id over to the new one, and let heartbeats reap the old.
        self._router.router_handover = True
        self._router.maxmsgsize = min(max_message_bytes, MAX_MESSAGE_BYTES)
        self._router.rcvhwm = 100
        _apply_heartbeats(self._router)
        _apply_server_curve(self._router, keys)
        self._router.bind(endpoints.episodes)
        self._monitor = self._router.get_monitor_socket(zmq.EVENT_HANDSHAKE_FAILED_AUTH)
        self._pub = self._ctx.socket(zmq.PUB)
        self._pub.linger = 0
        _apply_server_curve(self._pub, keys)
        self._pub.bind(endpoints.weights)
        # PULL, not SUB: a SUB that binds never received from a connecting PUB with this libzmq (4.3.5).
        self._poses = self._ctx.socket(zmq.PULL)
        self._poses.linger = 0
        self._poses.maxmsgsize = MAX_POSE_BYTES
        _apply_server_curve(self._poses, keys)
        self._poses.bind(endpoints.poses)
        self._peers: dict[bytes, str] = {}  # connection (routing id) -> the collector id its hello bound
        self._sessions: dict[bytes, str] = {}
        self._poller = zmq.Poller()
        for sock in (self._router, self._poses, self._monitor):
            self._poller.register(sock, zmq.POLLIN)
        self._closed = False

    def _reply(self, identity: bytes, message: dict[str, Any]) -> None:
        try:
            self._router.send_multipart([identity, pack(message)], flags=zmq.NOBLOCK)
        except zmq.ZMQError as exc:
            log.warning("reply to %r dropped: %s", identity, exc)

    def handle_router_message(self, identity: bytes, payload: bytes, user_id: str | None = None) -> None:
        """Handle one message from the episode link (``user_id``: the peer's CURVE public key, z85)."""
        msg: dict[str, Any] = {}
        try:
            msg = unpack(payload)
            kind = msg.get("kind")
            if kind == "hello":
                self._handle_hello(identity, msg, user_id)
            elif kind == "episode":
                self._handle_episode(identity, msg, user_id)
            else:
                raise WireError(f"unknown message kind {_shown(kind)}")
        except ValueError as exc:  # WireError, and the checks that raise ValueError
            self.stats.malformed += 1
            self._throttle("malformed", logging.WARNING, "malformed message from %r dropped: %s",
                           identity[:64], exc)  # fmt: skip
            self._refuse_message(identity, msg, exc)
        except Exception:  # noqa: BLE001 - no message may stop the learner; logged with its traceback
            self.stats.handler_errors += 1
            self._throttle("error", logging.ERROR, "message from %r dropped: its handling failed",
                           identity[:64], exc_info=True)  # fmt: skip

    def _handle_episode(self, identity: bytes, msg: dict[str, Any], user_id: str | None) -> None:
        collector_id = self._peers.get(identity)
        if collector_id is None:
            self._reply(identity, {"v": PROTOCOL_VERSION, "kind": "hello-first"})
            return
        if self._curve and (user_id is None or self._owners.get(collector_id) != user_id):
            self.stats.spoofed += 1
            raise WireError(f"episode for {collector_id!r} from a CURVE key that is not the one bound to it")
        claimed = msg.get("collector_id")
        if claimed != collector_id:
            self.stats.spoofed += 1
            raise WireError(f"episode for collector {_shown(claimed)} on the connection of {collector_id!r}")
        seq = msg.get("seq")
        if type(seq) is not int or not 0 <= seq < 2**63:
            raise WireError(f"episode without a non-negative integer seq (got {_shown(seq)})")
        if msg.get("cfg_hash") != self.cfg_hash:
            raise WireError(f"episode with config hash {_shown(msg.get('cfg_hash'))}")
        if self._on_episode(collector_id, seq, msg):
            self.stats.episodes_accepted += 1
            self._reply(identity, {"v": PROTOCOL_VERSION, "kind": "ack", "seq": seq})
        else:
            self.stats.not_stored += 1

    def _refuse_message(self, identity: bytes, msg: dict[str, Any], exc: ValueError) -> None:
        """Answer a malformed message with what was wrong; the connection and its handshake stay."""
        self.stats.refused_messages += 1
        kind, seq = msg.get("kind"), msg.get("seq")
        seq = seq if kind == "episode" and type(seq) is int else None
        if seq is not None:
            what = f"episode seq {seq}"
        elif isinstance(kind, str):
            what = f"{_shown(kind, 30)} message"
        else:
            what = "message"
        why = str(exc)
        if len(why) > MAX_REASON_CHARS:
            why = why[: MAX_REASON_CHARS - 3] + "..."
        self._reply(
            identity,
            {
                "v": PROTOCOL_VERSION,
                "kind": "refused",
                "reason": f"{what} refused as malformed: {why}",
                "learner_cfg_hash": self.cfg_hash,
                "peer_cfg_hash": None,
                "seq": seq,
            },
        )

    def _refuse(self, identity: bytes, reason: str, peer_hash: object = None) -> None:
        self.stats.refused_peers += 1
        self.stats.refusals = [*self.stats.refusals[-(MAX_REFUSALS_KEPT - 1) :], reason]
        self._throttle("refused", logging.ERROR, "%s", reason)
        self._peers.pop(identity, None)
        self._reply(
            identity,
            {
                "v": PROTOCOL_VERSION,
                "kind": "refused",
                "reason": reason,
                "learner_cfg_hash": self.cfg_hash,
                "peer_cfg_hash": peer_hash if isinstance(peer_hash, str) else None,
            },
        )

    def _handle_hello(self, identity: bytes, msg: dict[str, Any], user_id: str | None) -> None:
        version = msg.get("v")
        peer_hash = msg.get("cfg_hash")
        if version != PROTOCOL_VERSION or peer_hash != self.cfg_hash:
            self._refuse(
                identity,
                f"peer {_shown(msg.get('collector_id'))} refused: protocol {_shown(version)} (learner "
                f"{PROTOCOL_VERSION}), config hash {_shown(peer_hash)} (learner {self.cfg_hash!r})",
                peer_hash,
            )
            return
        try:
            collector_id = check_collector_id(msg.get("collector_id"))
        except CollectorIdError as exc:
            self._refuse(identity, f"peer refused: {exc}", peer_hash)
            return
        if identity != collector_id.encode():
            self.stats.spoofed += 1
            self._refuse(
                identity,
                f"hello for collector {collector_id!r} on the connection of {_shown(identity)}: a collector "
                "connects under its own id",
                peer_hash,
            )
            return
        if self._curve and not self._bind_key(identity, collector_id, user_id, peer_hash):
            return
        session = msg.get("session", "")
        session = session[:64] if isinstance(session, str) else ""
        previous = self._sessions.get(identity)
        if previous is not None and previous != session:
            self.stats.takeovers += 1
            log.warning(
                "collector %r reconnected from a new process (session %s, was %s): a restart, or two robots "
                "sharing one --id (each robot needs its own)",
                collector_id,
                session,
                previous,
            )
        for known in (self._sessions, self._peers):
            known.pop(identity, None)
            while len(known) >= MAX_HELLO_PEERS:
                known.pop(next(iter(known)))  # the oldest: if it is still there, it says hello again
        self._sessions[identity] = session
        self._peers[identity] = collector_id
        self._reply(identity, {"v": PROTOCOL_VERSION, "kind": "welcome", "cfg_hash": self.cfg_hash})

    def _bind_key(self, identity: bytes, collector_id: str, user_id: str | None, peer_hash: object) -> bool:
        """With CURVE: the id belongs to the first key that said hello with it. False (refused) otherwise."""
        owner = self._owners.get(collector_id)
        if user_id is None or (owner is not None and owner != user_id):
            self.stats.spoofed += 1
            where = f" (see {self._bindings_file})" if self._bindings_file is not None else ""
            self._refuse(
                identity,
                f"collector id {collector_id!r} belongs to another CURVE key{where}: each robot needs its own "
                "--id and key",
                peer_hash,
            )
            return False
        if owner is None:
            self._owners[collector_id] = user_id
            log.info("collector id %r bound to CURVE key %s", collector_id, user_id)
            if self._bindings_file is not None:
                try:
                    write_atomic(self._bindings_file, json.dumps(self._owners, indent=1).encode())
                except OSError as exc:
                    log.error("cannot write %s (%s): the binding holds until the learner stops",
                              self._bindings_file, exc)  # fmt: skip
        return True

    def handle_pose_message(self, payload: bytes) -> None:
        """Handle one message from the pose link (it needs no handshake: anything may arrive)."""
        try:
            pose = unpack(payload)
            if pose.get("kind") != "pose" or pose.get("v") != PROTOCOL_VERSION:
                raise WireError("not a pose of this protocol version")
            if self._on_pose is not None:
                self._on_pose(pose)
            self.stats.poses += 1
        except ValueError as exc:
            self.stats.malformed += 1
            self._throttle("pose", logging.WARNING, "malformed pose dropped: %s", exc)
        except Exception:  # noqa: BLE001 - no message may stop the learner; logged with its traceback
            self.stats.handler_errors += 1
            self._throttle("pose-error", logging.ERROR, "pose dropped: its handling failed", exc_info=True)

    def _user_id(self, frame: zmq.Frame) -> str | None:
        if not self._curve:
            return None
        try:
            value = frame.get("User-Id")
        except zmq.ZMQError:
            return None
        return value if isinstance(value, str) else None

    def poll(self, timeout_s: float) -> int:
        """Handle every message that arrives within ``timeout_s``; returns how many were handled."""
        handled = 0
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = max(0.0, deadline - time.monotonic())
            events = dict(self._poller.poll(int(remaining * 1000)))
            if not events:
                return handled
            if self._router in events:
                while True:
                    try:
                        frames = self._router.recv_multipart(flags=zmq.NOBLOCK, copy=False)
                    except zmq.Again:
                        break
                    if len(frames) == 2:
                        self.handle_router_message(frames[0].bytes, frames[1].bytes, self._user_id(frames[1]))
                    else:
                        self.stats.malformed += 1
                    handled += 1
            if self._poses in events:
                while True:
                    try:
                        payload = self._poses.recv(flags=zmq.NOBLOCK)
                    except zmq.Again:
                        break
                    handled += 1
                    self.handle_pose_message(payload)
            if self._monitor in events:
                while True:
                    try:
                        self._monitor.recv_multipart(flags=zmq.NOBLOCK)
                    except zmq.Again:
                        break
                    self.stats.auth_failures += 1
                    self._throttle("auth", logging.ERROR,
                                   "a peer failed CURVE authentication on the episode link and was refused")  # fmt: skip
            if remaining <= 0:
                return handled

    def publish_weights(self, envelope: dict[str, Any]) -> None:
        self._pub.send(pack(envelope))
        self.stats.weights_published += 1

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._router.disable_monitor()
        for sock in (self._monitor, self._router, self._pub, self._poses):
            sock.close(linger=0)
        if self._auth is not None:
            self._auth.stop()
        self._ctx.term()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
