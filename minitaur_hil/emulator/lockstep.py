"""The lockstep hand-off between the CAN host and physics.

A full set of motor commands leaves one control period *pending*; the period runs just before the host
handles its next frame (or at the next explicit ``Emulator.poll``). Physics therefore still happens after the
8th reply and before any later frame sees the state, but the control side has already read every reply of
its cycle by then: its reply receive times are spaced by the physics work between them, as on a real bus
where the robot moves between cycles, and no control thread waits on the GIL behind a whole period of
physics. ``SteppingBus`` is the seam: it wraps the emulator's bus for the ``DeviceHost``.
"""

from __future__ import annotations

from collections.abc import Callable

import can


class SteppingBus(can.BusABC):  # type: ignore[misc]
    """A bus wrapper whose ``recv`` runs ``before_frame()`` after a frame arrived and before it is returned."""

    def __init__(self, inner: can.BusABC, before_frame: Callable[[], None]) -> None:
        self._inner = inner
        self._before_frame = before_frame
        super().__init__(channel=getattr(inner, "channel_info", "lockstep"))
        self.channel_info = f"lockstep over {getattr(inner, 'channel_info', inner)}"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self._inner.recv(timeout)
        if msg is not None:
            self._before_frame()
        return msg, True

    def shutdown(self) -> None:
        """The inner bus belongs to the emulator, which shuts it down itself."""
        super().shutdown()
