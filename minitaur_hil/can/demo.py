"""A demo robot: emulated motors and IMU served on an in-process bus, driven by simple dynamics.

What the CLI talks to when no robot is configured, and what the tests and ``scripts/bench_can.py`` use as
the far end of the bus. Each motor is a rotor (inertia, viscous friction) driven by the firmware's own PD
law; the body gently rocks so the IMU shows something. Physics advances when a full set of commands has
arrived (lockstep, ``step_s`` per set) or by the wall time elapsed (``step_s=None``).

Usage::

    with DemoRobot() as robot:                      # its own uuid-named virtual channel
        bus = open_bus(robot.spec)
        with MotorBus(bus, robot.motor_configs, imu=Imu()) as motors:
            motors.enable(); motors.cycle([MotorCommand.hold(0.2, 5.0, 0.1)] * 8)

``DemoRobot(threaded=False)`` serves nothing by itself: pass ``after_send=robot.host.poll`` to the
``MotorBus`` to run devices and physics in the caller's thread.
"""

from __future__ import annotations

import math
import threading
import time
import uuid
from collections.abc import Sequence
from typing import Literal, Self

import can

from minitaur_hil.can.config import ImuConfig, MotorConfig, default_motor_configs
from minitaur_hil.can.devices import DeviceHost, EmulatedImu, EmulatedMotor, Firmware, FrameEvent
from minitaur_hil.can.spec import open_bus


class DemoRobot:
    """Emulated motors + IMU on ``virtual:<channel>`` (see the module docstring)."""

    def __init__(
        self,
        channel: str | None = None,
        motors: Sequence[MotorConfig] | None = None,
        imu: ImuConfig | None = None,
        *,
        firmware: Firmware = "stm32",
        step_s: float | None = 0.002,
        zero_silence_s: float = 0.2,
        threaded: bool = True,
        physics: bool = True,
        transport: Literal["virtual", "inproc"] = "virtual",
        inertia: float = 0.005,
        friction: float = 0.02,
    ) -> None:
        """
        :param physics: False leaves the devices' measured values to the caller (no dynamics, no IMU
            frames unless ``host.send_imu()`` is called).
        :param step_s: physics time per full command set (s); None follows the wall clock.
        :param zero_silence_s: how long an STM32-profile motor stays silent after a set-zero (s).
        :param transport: ``virtual`` (python-can) or ``inproc`` (no per-frame deep copy).
        :param inertia: rotor inertia, output side (kg·m²); :param friction: viscous friction (N·m·s/rad).
        """
        self.channel = channel or f"demo-{uuid.uuid4().hex[:12]}"
        self.spec = f"{transport}:{self.channel}"
        self.motor_configs = list(motors) if motors is not None else default_motor_configs()
        self.step_s = step_s
        self.threaded = threaded
        self.inertia, self.friction = inertia, friction
        self.sim_time = 0.0
        clock = self._clock if step_s is not None else time.monotonic
        self.motors = [
            EmulatedMotor(cfg, firmware=firmware, zero_silence_s=zero_silence_s, clock=clock)
            for cfg in self.motor_configs
        ]
        self.imu = EmulatedImu(imu)
        # Start away from zero so zeroing and holding visibly do something.
        self._q = [0.05 * (i + 1) * (-1) ** i for i in range(len(self.motors))]
        self._qd = [0.0] * len(self.motors)
        self._t_wall = self._t_start = time.monotonic()
        self.bus: can.BusABC = open_bus(self.spec)
        self.host = DeviceHost(self.bus, self.motors, self.imu)
        if physics:
            self.host.on_after_frame(self._after_frame)
        self._publish()
        self._closed = False
        self._stream_stop = threading.Event()
        self._stream: threading.Thread | None = None

    def _clock(self) -> float:
        return self.sim_time

    def start(self) -> Self:
        if self.threaded:
            self.host.start()
        return self

    def _after_frame(self, event: FrameEvent) -> None:
        if not event.full_set:
            return
        if self.step_s is not None:
            dt = self.step_s
        else:
            now = time.monotonic()
            dt, self._t_wall = min(0.05, now - self._t_wall), now
        self.step(dt)
        self.host.send_imu()

    def step(self, dt: float) -> None:
        """Advance the rotors and the rocking body by ``dt`` seconds (1 ms sub-steps)."""
        n = max(1, math.ceil(dt / 0.001))
        h = dt / n
        for _ in range(n):
            for i, m in enumerate(self.motors):
                tau = m.torque(self._q[i], self._qd[i], h)
                acc = (tau - self.friction * self._qd[i]) / self.inertia
                self._qd[i] += acc * h
                self._q[i] += self._qd[i] * h
                m.set_measured(self._q[i], self._qd[i], tau, 30.0 + 0.5 * abs(tau))
            self.sim_time += h
        self._publish()

    def _publish(self) -> None:
        for i, m in enumerate(self.motors):
            m.set_measured(
                self._q[i], self._qd[i], 0.0 if not m.enabled else m.torque(self._q[i], self._qd[i])
            )
        self._publish_imu()

    def _publish_imu(self) -> None:
        t = self.sim_time if self.step_s is not None else time.monotonic() - self._t_start
        w = 2 * math.pi * 0.5
        self.imu.set_measured(
            0.03 * math.sin(w * t),
            0.02 * math.cos(w * t),
            0.03 * w * math.cos(w * t),
            -0.02 * w * math.sin(w * t),
            t,
        )

    def start_imu_stream(self, rate_hz: float) -> None:
        """Publish IMU samples at ``rate_hz`` from a thread (wall-clock mode), as a free-running device does."""
        if self._stream is not None or rate_hz <= 0:
            return

        def run() -> None:
            while not self._stream_stop.wait(1.0 / rate_hz):
                self._publish_imu()
                self.host.send_imu()

        self._stream = threading.Thread(target=run, name="demo-imu", daemon=True)
        self._stream.start()

    @property
    def positions(self) -> list[float]:
        """Physics-frame rotor angles (rad), motor side."""
        return list(self._q)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._stream_stop.set()
        if self._stream is not None:
            self._stream.join(timeout=2.0)
        self.host.close()
        self.bus.shutdown()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
