"""The connecting side of the ZeroMQ links: a collector's episode/weights client and the mocap job's pose
publisher (the learner's bound side and what the two share are in :mod:`minitaur_hil.system.zmq_link`).

Nothing here ever blocks the caller for longer than the timeout it passes: sends use NOBLOCK with IMMEDIATE, so
a collector whose learner is away keeps spooling.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from typing import Any, Self

import zmq

from minitaur_hil.system.keys import CurveKeys, require_curve_off_loopback
from minitaur_hil.system.spool import Spool, check_collector_id
from minitaur_hil.system.wire import MAX_MESSAGE_BYTES, PROTOCOL_VERSION, WireError, pack, unpack
from minitaur_hil.system.zmq_link import (
    LearnerEndpoints,
    LinkRefusedError,
    _apply_client_curve,
    _apply_heartbeats,
)

__all__ = ["CollectorClient", "CollectorLinkStats", "PosePublisher"]

log = logging.getLogger(__name__)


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
        self._dealer.maxmsgsize = MAX_MESSAGE_BYTES
        self._dealer.identity = collector_id.encode()
        _apply_client_curve(self._dealer, keys)
        self._dealer.connect(endpoints.episodes)
        self._sub = self._ctx.socket(zmq.SUB)
        self._sub.linger = 0
        self._sub.conflate = True
        self._sub.maxmsgsize = MAX_MESSAGE_BYTES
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
