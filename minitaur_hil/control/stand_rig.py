"""A robot on a stand in single-thread lockstep, built from the drivers' device models only (no pybullet).

Eight ``EmulatedMotor`` + an ``EmulatedImu`` served by a ``DeviceHost`` on a private virtual bus; the
``MotorBus`` pumps the host right after sending (``after_send``), and when the 8th command of a set arrives each
motor's firmware torque drives one joint (inertia, viscous friction, no gravity) for one bus period of sim time.
Deterministic and cheap: the control loop's tests and the lockstep rate benchmark use it to measure the loop,
the drivers and the device models without a physics engine in the way.
"""

from __future__ import annotations

import uuid
from collections.abc import Callable

import can
import numpy as np

from minitaur_hil.can.config import ImuConfig, default_motor_configs
from minitaur_hil.can.devices import DeviceHost, EmulatedImu, EmulatedMotor, FrameEvent
from minitaur_hil.can.imu import Imu
from minitaur_hil.can.motor_bus import MotorBus
from minitaur_hil.can.spec import open_bus
from minitaur_hil.control.clock import SimClock
from minitaur_hil.control.devices import ImuAdapter, MotorBusAdapter, RobotIO

__all__ = ["LockstepStandRig"]

SUBSTEP_S = 0.001
INERTIA = 0.004  # kg·m², rotor + upper link
FRICTION = 0.08  # N·m·s/rad


class LockstepStandRig:
    """Device models + joints on a stand, advanced ``period_s`` of sim time per full command set."""

    def __init__(self, period_s: float, pose: float = 2.0) -> None:
        self.period_s = period_s
        self.t = 0.0
        self.channel = f"stand-rig-{uuid.uuid4().hex}"
        self.configs = default_motor_configs()
        self.motors = [EmulatedMotor(c, clock=lambda: self.t) for c in self.configs]
        self.imu = EmulatedImu(ImuConfig())
        self.bus = can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False)
        self.host = DeviceHost(self.bus, self.motors, self.imu)
        self.host.on_after_frame(self._after_frame)
        self.direction = np.array([c.direction for c in self.configs], dtype=float)
        self.q = np.full(8, pose)  # joint side, rad
        self.qd = np.zeros(8)
        #: Roll as a function of sim time (tests tilt the robot with it).
        self.roll_at: Callable[[float], float] = lambda t: 0.0
        self.motor_bus: MotorBus | None = None
        self._client: can.BusABC | None = None
        self._publish()
        self.host.send_imu()

    def _after_frame(self, event: FrameEvent) -> None:
        if not event.full_set:
            return
        for _ in range(max(1, round(self.period_s / SUBSTEP_S))):
            for i, motor in enumerate(self.motors):
                d = self.direction[i]
                tau = d * motor.torque(d * self.q[i], d * self.qd[i], SUBSTEP_S)
                self.qd[i] += (tau - FRICTION * self.qd[i]) / INERTIA * SUBSTEP_S
                self.q[i] += self.qd[i] * SUBSTEP_S
        self.t += self.period_s
        self._publish()
        self.host.send_imu()

    def _publish(self) -> None:
        for i, motor in enumerate(self.motors):
            d = self.direction[i]
            motor.set_measured(d * self.q[i], d * self.qd[i], 0.0)
        self.imu.set_measured(self.roll_at(self.t), 0.0, 0.0, 0.0, self.t)

    def robot_io(self, reply_timeout_s: float = 0.005) -> RobotIO:
        """The loop's I/O on this rig (IMU ages in sim time, as in lockstep emulation)."""
        self._client = bus = open_bus(f"virtual:{self.channel}")
        imu = Imu(ImuConfig())
        self.motor_bus = MotorBus(
            bus,
            self.configs,
            reply_timeout_s=reply_timeout_s,
            imu=imu,
            after_send=lambda: self.host.poll(0.0),
        )
        return RobotIO(
            MotorBusAdapter(self.motor_bus),
            ImuAdapter(imu, sim_time=lambda: self.t),
            None,
            closers=[bus.shutdown],
        )

    def clock(self) -> SimClock:
        return SimClock(lambda: self.t)

    def any_enabled(self) -> bool:
        return any(m.enabled for m in self.motors)

    def close(self) -> None:
        self.host.close()
        self.bus.shutdown()
