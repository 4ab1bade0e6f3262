"""A robot on a stand built from the drivers' device models only (no pybullet), in lockstep or real time.

Eight ``EmulatedMotor`` + an ``EmulatedImu`` served by a ``DeviceHost`` on a private virtual bus; when the 8th
command of a set arrives each motor's firmware torque drives one joint (inertia, viscous friction, no gravity).

* lockstep (default): the ``MotorBus`` pumps the host right after sending (``after_send``), one bus period of sim
  time per full set; single thread, deterministic. The loop tests and the lockstep rate benchmark use it to
  measure the loop, the drivers and the device models without a physics engine in the way.
* ``realtime=True``: the host serves from its own thread and joints advance by the wall time since the last set,
  like hardware on a stand (the real-time benchmark).
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable, Sequence

import can
import numpy as np

from minitaur_hil.can.config import ImuConfig, MotorConfig, default_motor_configs
from minitaur_hil.can.devices import DeviceHost, EmulatedImu, EmulatedMotor, FrameEvent
from minitaur_hil.can.imu import Imu
from minitaur_hil.can.motor_bus import MotorBus
from minitaur_hil.can.spec import open_bus
from minitaur_hil.control.clock import LoopClock, RealTimeClock, SimClock
from minitaur_hil.control.devices import ImuAdapter, MotorBusAdapter, RobotIO

__all__ = ["StandRig"]

SUBSTEP_S = 0.001
INERTIA = 0.004  # kg·m², rotor + upper link
FRICTION = 0.08  # N·m·s/rad


class StandRig:
    """Device models + joints on a stand, advanced ``period_s`` of sim time per full command set (lockstep) or by
    the elapsed wall time (``realtime``)."""

    def __init__(
        self,
        period_s: float,
        pose: float = 2.0,
        *,
        realtime: bool = False,
        motors: Sequence[MotorConfig] | None = None,
    ) -> None:
        """:param motors: the motors on this rig's bus (default: all 8 of ``default_motor_configs()``); a subset
        emulates one bus of a multi-bus robot (the full set that advances the joints is then that subset)."""
        self.period_s = period_s
        self.realtime = realtime
        self._t0 = time.monotonic()
        self.t = 0.0
        self.channel = f"stand-rig-{uuid.uuid4().hex}"
        self.configs = list(motors) if motors is not None else default_motor_configs()
        self.motors = [EmulatedMotor(c, clock=self._now) for c in self.configs]
        self.imu = EmulatedImu(ImuConfig())
        self.bus = can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False)
        self.host = DeviceHost(self.bus, self.motors, self.imu)
        self.host.on_after_frame(self._after_frame)
        self.direction = np.array([c.direction for c in self.configs], dtype=float)
        self.q = np.full(len(self.configs), pose)  # joint side, rad
        self.qd = np.zeros(len(self.configs))
        #: Roll as a function of sim time (tests tilt the robot with it).
        self.roll_at: Callable[[float], float] = lambda t: 0.0
        self.motor_bus: MotorBus | None = None
        self._client: can.BusABC | None = None
        self._publish()
        self.host.send_imu()
        if realtime:
            self.host.start()

    def _now(self) -> float:
        return time.monotonic() - self._t0 if self.realtime else self.t

    def _after_frame(self, event: FrameEvent) -> None:
        if not event.full_set:
            return
        dt = min(self._now() - self.t, 0.1) if self.realtime else self.period_s
        for _ in range(max(1, round(dt / SUBSTEP_S))):
            for i, motor in enumerate(self.motors):
                d = self.direction[i]
                tau = d * motor.torque(d * self.q[i], d * self.qd[i], SUBSTEP_S)
                self.qd[i] += (tau - FRICTION * self.qd[i]) / INERTIA * SUBSTEP_S
                self.q[i] += self.qd[i] * SUBSTEP_S
        self.t = self._now() if self.realtime else self.t + self.period_s
        self._publish()
        self.host.send_imu()

    def _publish(self) -> None:
        for i, motor in enumerate(self.motors):
            d = self.direction[i]
            motor.set_measured(d * self.q[i], d * self.qd[i], 0.0)
        self.imu.set_measured(self.roll_at(self.t), 0.0, 0.0, 0.0, self.t)

    def robot_io(self, reply_timeout_s: float = 0.005) -> RobotIO:
        """The loop's I/O on this rig (in lockstep, IMU ages in sim time as in lockstep emulation)."""
        self._client = bus = open_bus(f"virtual:{self.channel}")
        imu = Imu(ImuConfig())
        self.motor_bus = MotorBus(
            bus,
            self.configs,
            reply_timeout_s=reply_timeout_s,
            imu=imu,
            after_send=None if self.realtime else (lambda: self.host.poll(0.0)),
        )
        sim_time = None if self.realtime else (lambda: self.t)
        closers: list[Callable[[], object]] = [bus.shutdown, self.motor_bus.close]
        return RobotIO(
            MotorBusAdapter(self.motor_bus), ImuAdapter(imu, sim_time=sim_time), None, closers=closers
        )

    def clock(self) -> LoopClock:
        return RealTimeClock() if self.realtime else SimClock(lambda: self.t)

    def any_enabled(self) -> bool:
        return any(m.enabled for m in self.motors)

    def close(self) -> None:
        self.host.close()
        self.bus.shutdown()
