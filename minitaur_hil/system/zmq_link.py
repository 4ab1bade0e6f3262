"""ZeroMQ links between the jobs. The learner binds; collectors and mocap hosts connect.

| link | sockets | rule |
|---|---|---|
| episodes, collector -> learner | DEALER -> ROUTER | handshake first (protocol version + config hash); every episode is spooled on disk before it is sent and deleted only when the learner acks it; the learner drops duplicates by (collector id, seq) |
| weights, learner -> collectors | PUB -> SUB (CONFLATE) | latest only; applied by the collector between episodes |
| poses, mocap job -> learner | PUSH (connects) -> PULL (binds) | every pose, on the common clock; dropped (counted) when the learner is away |

Nothing here ever blocks the caller for longer than the timeout it passes: sends use NOBLOCK with IMMEDIATE,
so a collector whose learner is away keeps spooling. Any endpoint off loopback needs CURVE keys.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Self

import zmq

from minitaur_hil.system.keys import CurveKeys, require_curve_off_loopback
from minitaur_hil.system.spool import Spool, check_collector_id
from minitaur_hil.system.wire import PROTOCOL_VERSION, WireError, pack, unpack

log = logging.getLogger(__name__)


class LinkRefusedError(RuntimeError):
    """The learner refused this peer (another protocol version or config hash)."""


@dataclass(frozen=True)
class LearnerEndpoints:
    episodes: str = "tcp://127.0.0.1:5555"
    weights: str = "tcp://127.0.0.1:5556"
    poses: str = "tcp://127.0.0.1:5557"

    @classmethod
    def on_host(cls, host: str, base_port: int = 5555) -> LearnerEndpoints:
        return cls(
            f"tcp://{host}:{base_port}", f"tcp://{host}:{base_port + 1}", f"tcp://{host}:{base_port + 2}"
        )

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
    refusals: list[str] = field(default_factory=list)


class LearnerServer:
    """The learner's side: accepts handshakes and episodes, publishes weights, collects poses.

    :param on_episode: called with (collector_id, seq, envelope) for every episode from a peer that passed
        the handshake; returns True when the episode was stored (then it is acked) or was a duplicate.
    :param on_pose: called with each pose envelope from a mocap job.
    """

    def __init__(
        self,
        endpoints: LearnerEndpoints,
        cfg_hash: str,
        on_episode: Callable[[str, int, dict[str, Any]], bool],
        on_pose: Callable[[dict[str, Any]], None] | None = None,
        keys: CurveKeys | None = None,
    ) -> None:
        for endpoint in endpoints.all():
            require_curve_off_loopback(endpoint, keys)
        self.cfg_hash = cfg_hash
        self.stats = LearnerLinkStats()
        self._on_episode = on_episode
        self._on_pose = on_pose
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
        _apply_server_curve(self._poses, keys)
        self._poses.bind(endpoints.poses)
        self._peers: set[bytes] = set()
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

    def _handle_router(self, identity: bytes, payload: bytes) -> None:
        try:
            msg = unpack(payload)
            kind = msg.get("kind")
            if kind == "hello":
                self._handle_hello(identity, msg)
            elif kind == "episode":
                if identity not in self._peers:
                    self._reply(identity, {"v": PROTOCOL_VERSION, "kind": "hello-first"})
                    return
                collector_id = check_collector_id(str(msg.get("collector_id")))
                seq = msg.get("seq")
                if not isinstance(seq, int):
                    raise WireError("episode without an integer seq")
                if msg.get("cfg_hash") != self.cfg_hash:
                    raise WireError(f"episode with config hash {msg.get('cfg_hash')!r}")
                stored = self._on_episode(collector_id, seq, msg)
                if stored:
                    self._reply(identity, {"v": PROTOCOL_VERSION, "kind": "ack", "seq": seq})
            else:
                raise WireError(f"unknown message kind {kind!r}")
        except (WireError, ValueError) as exc:
            self.stats.malformed += 1
            log.warning("malformed message from %r: %s", identity, exc)

    def _handle_hello(self, identity: bytes, msg: dict[str, Any]) -> None:
        version = msg.get("v")
        peer_hash = msg.get("cfg_hash")
        if version != PROTOCOL_VERSION or peer_hash != self.cfg_hash:
            reason = (
                f"peer {msg.get('collector_id')!r} refused: protocol {version!r} (learner {PROTOCOL_VERSION}), "
                f"config hash {peer_hash!r} (learner {self.cfg_hash!r})"
            )
            self.stats.refused_peers += 1
            self.stats.refusals.append(reason)
            log.error(reason)
            self._peers.discard(identity)
            self._reply(
                identity,
                {
                    "v": PROTOCOL_VERSION,
                    "kind": "refused",
                    "reason": reason,
                    "learner_cfg_hash": self.cfg_hash,
                    "peer_cfg_hash": peer_hash,
                },
            )
            return
        session = str(msg.get("session", ""))
        previous = self._sessions.get(identity)
        if previous is not None and previous != session:
            self.stats.takeovers += 1
            log.warning(
                "collector %r reconnected from a new process (session %s, was %s): a restart, or two robots "
                "sharing one --id (each robot needs its own)",
                msg.get("collector_id"),
                session,
                previous,
            )
        self._sessions[identity] = session
        self._peers.add(identity)
        self._reply(identity, {"v": PROTOCOL_VERSION, "kind": "welcome", "cfg_hash": self.cfg_hash})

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
                        frames = self._router.recv_multipart(flags=zmq.NOBLOCK)
                    except zmq.Again:
                        break
                    if len(frames) == 2:
                        self._handle_router(frames[0], frames[1])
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
                    try:
                        pose = unpack(payload)
                        if pose.get("kind") != "pose" or pose.get("v") != PROTOCOL_VERSION:
                            raise WireError("not a pose of this protocol version")
                    except WireError as exc:
                        self.stats.malformed += 1
                        log.warning("malformed pose: %s", exc)
                        continue
                    self.stats.poses += 1
                    if self._on_pose is not None:
                        self._on_pose(pose)
            if self._monitor in events:
                while True:
                    try:
                        self._monitor.recv_multipart(flags=zmq.NOBLOCK)
                    except zmq.Again:
                        break
                    self.stats.auth_failures += 1
                    log.error("a peer failed CURVE authentication on the episode link and was refused")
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


@dataclass
class CollectorLinkStats:
    sent: int = 0
    resent: int = 0
    acked: int = 0
    send_would_block: int = 0
    weights_received: int = 0
    malformed: int = 0


class CollectorClient:
    """A collector's side of the link. Call :meth:`service` between episodes; it never blocks long.

    Every episode goes to the on-disk :class:`Spool` first and leaves it only when acked, so a learner that is
    away, restarting or slow loses nothing; unacked episodes are re-sent every ``resend_s``.
    """

    def __init__(
        self,
        endpoints: LearnerEndpoints,
        collector_id: str,
        cfg_hash: str,
        spool: Spool,
        keys: CurveKeys | None = None,
        resend_s: float = 2.0,
    ) -> None:
        for endpoint in (endpoints.episodes, endpoints.weights):
            require_curve_off_loopback(endpoint, keys)
        self.collector_id = check_collector_id(collector_id)
        self.session = os.urandom(8).hex()  # tells a restarted (or a second) process with this id apart
        self.cfg_hash = cfg_hash
        self.spool = spool
        self.stats = CollectorLinkStats()
        self.resend_s = resend_s
        self._ctx = zmq.Context()
        self._dealer = self._ctx.socket(zmq.DEALER)
        self._dealer.linger = 0
        _apply_heartbeats(self._dealer)
        self._dealer.immediate = True
        self._dealer.sndhwm = 64
        self._dealer.identity = collector_id.encode()
        _apply_client_curve(self._dealer, keys)
        self._dealer.connect(endpoints.episodes)
        self._sub = self._ctx.socket(zmq.SUB)
        self._sub.linger = 0
        self._sub.conflate = True
        _apply_client_curve(self._sub, keys)
        self._sub.subscribe(b"")
        self._sub.connect(endpoints.weights)
        self.connected = False
        self._hello_sent_at = -1e9
        self._last_sent: dict[int, float] = {}
        self._closed = False

    def _send(self, payload: bytes) -> bool:
        try:
            self._dealer.send(payload, flags=zmq.NOBLOCK)
            return True
        except zmq.Again:
            self.stats.send_would_block += 1
            return False

    def _drain_replies(self) -> None:
        while True:
            try:
                payload = self._dealer.recv(flags=zmq.NOBLOCK)
            except zmq.Again:
                return
            try:
                msg = unpack(payload)
            except WireError:
                self.stats.malformed += 1
                continue
            kind = msg.get("kind")
            if kind == "welcome":
                self.connected = True
            elif kind == "refused":
                raise LinkRefusedError(
                    f"learner refused collector {self.collector_id!r}: {msg.get('reason')} "
                    f"(learner config hash {msg.get('learner_cfg_hash')!r}, ours {self.cfg_hash!r})"
                )
            elif kind == "hello-first":
                self.connected = False
                self._hello_sent_at = -1e9
            elif kind == "ack" and isinstance(msg.get("seq"), int):
                self.spool.ack(msg["seq"])
                self._last_sent.pop(msg["seq"], None)
                self.stats.acked += 1

    def service(self, timeout_s: float = 0.0) -> None:
        """Handshake, read acks, (re)send spooled episodes; waits at most ``timeout_s`` for replies."""
        now = time.monotonic()
        if not self.connected and now - self._hello_sent_at > 1.0:
            hello = {
                "v": PROTOCOL_VERSION, "kind": "hello", "cfg_hash": self.cfg_hash,
                "collector_id": self.collector_id, "session": self.session,
            }  # fmt: skip
            if self._send(pack(hello)):
                self._hello_sent_at = now
        if timeout_s > 0:
            self._dealer.poll(int(timeout_s * 1000), zmq.POLLIN)
        self._drain_replies()
        if not self.connected:
            return
        for seq in self.spool.pending():
            last = self._last_sent.get(seq)
            if last is not None and now - last < self.resend_s:
                continue
            if not self._send(self.spool.load(seq)):
                break
            if last is None:
                self.stats.sent += 1
            else:
                self.stats.resent += 1
            self._last_sent[seq] = now

    def send_episode(self, seq: int, envelope: dict[str, Any]) -> None:
        """Spool the episode durably, then try to send it now (never blocks)."""
        self.spool.put(seq, envelope)
        self.service()

    def flush(self, timeout_s: float) -> bool:
        """Service until every spooled episode is acked or ``timeout_s`` passes; True when the spool is empty."""
        deadline = time.monotonic() + timeout_s
        while len(self.spool) and time.monotonic() < deadline:
            self.service(timeout_s=0.05)
        return len(self.spool) == 0

    def poll_weights(self) -> dict[str, Any] | None:
        """The newest weights envelope published since the last call, or None."""
        latest: dict[str, Any] | None = None
        while True:
            try:
                payload = self._sub.recv(flags=zmq.NOBLOCK)
            except zmq.Again:
                break
            try:
                msg = unpack(payload)
            except WireError:
                self.stats.malformed += 1
                continue
            if msg.get("kind") == "weights" and msg.get("cfg_hash") == self.cfg_hash:
                latest = msg
                self.stats.weights_received += 1
        return latest

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._dealer.close(linger=0)
        self._sub.close(linger=0)
        self._ctx.term()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class PosePublisher:
    """The mocap job's side: pushes every pose to the learner (PUSH connects to the learner's PULL)."""

    def __init__(self, endpoint: str, keys: CurveKeys | None = None) -> None:
        require_curve_off_loopback(endpoint, keys)
        self._ctx = zmq.Context()
        self._pub = self._ctx.socket(zmq.PUSH)
        self._pub.linger = 0
        self._pub.sndhwm = 10_000
        self._pub.immediate = True
        _apply_client_curve(self._pub, keys)
        self._pub.connect(endpoint)
        self.sent = 0
        self.dropped = 0
        self._closed = False

    def publish(self, pose: dict[str, Any]) -> None:
        try:
            self._pub.send(pack({"v": PROTOCOL_VERSION, "kind": "pose", **pose}), flags=zmq.NOBLOCK)
            self.sent += 1
        except zmq.Again:
            self.dropped += 1

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._pub.close(linger=0)
        self._ctx.term()
