"""A scripted moving body for ``mocap serve``: a lab-network or client check without the emulator."""

from __future__ import annotations

import math
import time
from collections.abc import Callable

from minitaur_hil.mocap.sample import RigidBodyPose
from minitaur_hil.mocap.vicon import ViconObject


class CirclingBody:
    """A pose provider: one body driving a horizontal circle, nose along the direction of travel.

    :param body_id: streaming id.
    :param name: name announced in the model definitions.
    :param radius_m: circle radius in metres (0 = stand still at the origin).
    :param speed_mps: speed along the circle in metres per second.
    :param height_m: constant height above the floor (Z-up) in metres.
    :param clock: time source in seconds (monotonic by default).
    """

    def __init__(
        self,
        body_id: int = 1,
        name: str = "robot",
        *,
        radius_m: float = 1.0,
        speed_mps: float = 0.3,
        height_m: float = 0.2,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.body_id = body_id
        self.name = name
        self.radius_m = radius_m
        self.speed_mps = speed_mps
        self.height_m = height_m
        self._clock = clock
        self._t0 = clock()

    def pose_at(self, t: float) -> RigidBodyPose:
        """The pose ``t`` seconds after the start."""
        if self.radius_m <= 0:
            return RigidBodyPose(self.body_id, self.name, (0.0, 0.0, self.height_m), (0.0, 0.0, 0.0, 1.0))
        angle = self.speed_mps * t / self.radius_m
        x, y = self.radius_m * math.cos(angle), self.radius_m * math.sin(angle)
        yaw = angle + math.pi / 2  # tangent to the circle, counter-clockwise
        quat = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
        return RigidBodyPose(self.body_id, self.name, (x, y, self.height_m), quat)

    def __call__(self) -> list[RigidBodyPose]:
        return [self.pose_at(self._clock() - self._t0)]

    def vicon_object(self) -> ViconObject:
        """The current pose as a Vicon object (millimetres, Euler XYZ; the body only yaws)."""
        pose = self()[0]
        _, _, qz, qw = pose.quat
        x, y, z = pose.pos
        return ViconObject(
            self.name, (x * 1000.0, y * 1000.0, z * 1000.0), (0.0, 0.0, 2.0 * math.atan2(qz, qw))
        )
