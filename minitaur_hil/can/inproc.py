"""``inproc:NAME``: an in-process bus like python-can's ``virtual``, built for speed where frames are many
(``scripts/bench_can.py``, ``bench_emulator.py``, ``StandRig(transport="inproc")``). ``train`` and the built-in
emulator open ``virtual:`` buses, not this one.

python-can's virtual bus deep-copies every frame per receiver into a ``queue.Queue``; this bus builds one
fresh ``can.Message`` per send, shares it between receivers and uses ``queue.SimpleQueue``. Receivers must
not modify received frames (``MotorBus``, ``DeviceHost``, ``Imu`` and the socketcand server do not).
Semantics otherwise match ``virtual``: every other bus on the same channel in this process receives each
frame, own frames only with ``receive_own_messages``, no arbitration or bit timing.

Usage::

    bus = open_bus("inproc:robot")          # or InProcessBus("robot")
    far = open_bus("inproc:robot")
"""

from __future__ import annotations

import queue
import threading
import time
from typing import Any

import can

_channels: dict[str, list[InProcessBus]] = {}
_lock = threading.Lock()


def open_channels() -> list[str]:
    """Channels with at least one open bus (a leak check for tests)."""
    with _lock:
        return list(_channels)


class InProcessBus(can.BusABC):
    """One node on an in-process channel."""

    def __init__(self, channel: str, receive_own_messages: bool = False, **kwargs: Any) -> None:
        self._queue: queue.SimpleQueue[can.Message] = queue.SimpleQueue()
        self.receive_own_messages = receive_own_messages
        self.channel_info = f"in-process channel {channel!r}"
        self._name = str(channel)
        super().__init__(channel=channel, **kwargs)
        self._peers: list[InProcessBus] = []
        with _lock:
            # Replace, never mutate, the peer list: a send in another thread iterates a stable snapshot.
            peers = [*_channels.get(self._name, []), self]
            for p in peers:
                p._peers = peers
            _channels[self._name] = peers
        self._open = True

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self._open:
            raise can.CanOperationError("Cannot operate on a closed bus")
        frame = can.Message(
            timestamp=time.time(),
            arbitration_id=msg.arbitration_id,
            is_extended_id=msg.is_extended_id,
            is_remote_frame=msg.is_remote_frame,
            is_error_frame=msg.is_error_frame,
            channel=self._name,
            dlc=msg.dlc,
            data=bytes(msg.data),
            is_fd=msg.is_fd,
            is_rx=True,
        )
        for peer in self._peers:
            if peer is not self or self.receive_own_messages:
                peer._queue.put(frame)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try:
            if timeout is not None and timeout <= 0:
                return self._queue.get_nowait(), False
            return self._queue.get(timeout=timeout), False
        except queue.Empty:
            return None, False

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """Like ``BusABC.recv``; skips the filter loop when no filters are set (the common case)."""
        if self._filters is None:
            return self._recv_internal(timeout)[0]
        return super().recv(timeout)

    def shutdown(self) -> None:
        if getattr(self, "_open", False):
            self._open = False
            with _lock:
                peers = [p for p in _channels.get(self._name, []) if p is not self]
                # Replace the list so a concurrent send iterates a consistent snapshot.
                for p in peers:
                    p._peers = peers
                if peers:
                    _channels[self._name] = peers
                else:
                    _channels.pop(self._name, None)
        super().shutdown()
