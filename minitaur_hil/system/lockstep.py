"""Lockstep emulation keeps mocap in step with physics.

In lockstep the loop runs as fast as physics, and the emulator's NatNet frames travel over loopback UDP to the
client's receive thread, which on a loaded CPU can fall several control periods behind; the supervisor would
then see a stale pose that no real robot would have. :class:`LockstepMocap` waits (bounded, on the wall clock)
until the pose the emulator sent for the current sim time has arrived, so the loop, the safety checks and the
recorded mocap track see what they would see in real time.
"""

from __future__ import annotations

import time

from minitaur_hil.control.clock import LoopClock
from minitaur_hil.robot.io import MocapIO, PoseReading


class LockstepMocap:
    """A ``MocapIO`` that returns the newest pose once it is no older than one mocap frame in sim time."""

    def __init__(
        self, inner: MocapIO, clock: LoopClock, frame_period_s: float = 1.0 / 120.0, max_wait_s: float = 0.2
    ) -> None:
        self.inner = inner
        self.clock = clock
        self.frame_period_s = frame_period_s
        self.max_wait_s = max_wait_s
        self.waits = 0
        self.timeouts = 0

    def latest(self) -> PoseReading | None:
        due = self.clock.now() - self.frame_period_s - 1e-6
        pose = self.inner.latest()
        if pose is None or pose.t_mocap is None or pose.t_mocap >= due:
            return pose
        self.waits += 1
        deadline = time.monotonic() + self.max_wait_s
        while time.monotonic() < deadline:
            time.sleep(0.0001)
            pose = self.inner.latest()
            if pose is not None and pose.t_mocap is not None and pose.t_mocap >= due:
                return pose
        self.timeouts += 1  # really lost (e.g. an injected mocap fault): the supervisor decides
        return pose
