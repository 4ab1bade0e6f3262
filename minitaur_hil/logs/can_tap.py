"""Feed raw CAN frames into the recorder from a python-can ``Notifier`` or a driver's frame hook."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable

import can

from minitaur_hil.logs.recorder import EpisodeRecorder


class RecorderListener(can.Listener):  # type: ignore[misc]
    """A ``can.Listener`` that logs every frame it sees to ``/can`` (never blocks: see ``log_can``).

    :param clock_ns: maps a python-can timestamp (s) to the log's clock (ns); default: the frame's own
        timestamp, which python-can's virtual and socketcan buses take from the wall clock; a frame
        without one gets ``time.time_ns()``.
    :param sent_ids: arbitration ids the host sends (the MIT command ids): a passive tap receives every
        frame, so without this all frames are logged as received.
    """

    def __init__(
        self,
        recorder: EpisodeRecorder,
        *,
        clock_ns: Callable[[float], int] | None = None,
        sent_ids: Iterable[int] = (),
    ) -> None:
        self._recorder = recorder
        self._clock_ns = clock_ns
        self._sent_ids = frozenset(sent_ids)

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_remote_frame:
            return
        if self._clock_ns is not None:
            t_ns = self._clock_ns(msg.timestamp)
        else:
            t_ns = int(msg.timestamp * 1e9) if msg.timestamp else time.time_ns()
        is_rx = msg.is_rx and msg.arbitration_id not in self._sent_ids
        self._recorder.log_can(t_ns, msg.arbitration_id, bytes(msg.data), msg.is_extended_id, is_rx)

    def stop(self) -> None:
        """Nothing to release: the recorder is closed by its owner."""
