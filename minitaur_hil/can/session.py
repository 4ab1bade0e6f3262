"""Which CAN bus and devices a command talks to, and the connection to them.

With no robot file and no bus spec, commands run against the device models: a ``DemoRobot`` on its own
virtual channel, so a newcomer can try ``minitaur-hil motors status`` at once.

Usage::

    target = resolve_target(robot=None, bus=None)        # -> the demo robot
    with connect(target) as conn:                         # conn.bus, conn.demo (None on real hardware)
        motors = MotorBus(conn.bus, target.motors, imu=Imu(target.imu))
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import can

from minitaur_hil.can.config import ImuConfig, MotorConfig, default_motor_configs
from minitaur_hil.can.demo import DemoRobot
from minitaur_hil.can.motor_bus import MotorBus, MotorCommand
from minitaur_hil.can.spec import open_bus, parse_bus_spec


@dataclass(frozen=True)
class CanTarget:
    """What to connect to. ``spec`` None means the built-in device models."""

    spec: str | None
    motors: list[MotorConfig]
    imu: ImuConfig
    bitrate: int = 1_000_000
    description: str = ""

    @property
    def is_demo(self) -> bool:
        return self.spec is None


def resolve_target(robot: Path | None, bus: str | None) -> CanTarget:
    """Combine a robot file and a bus spec (the spec wins).

    :raises minitaur_hil.config.RobotConfigError: for a bad robot file.
    :raises minitaur_hil.can.spec.BusSpecError: for a bad bus spec.
    """
    if bus is not None:
        parse_bus_spec(bus)
    if robot is None:
        if bus is None:
            return CanTarget(
                None,
                default_motor_configs(),
                ImuConfig(),
                description="no robot configured: the built-in device models on a virtual bus",
            )
        return CanTarget(bus, default_motor_configs(), ImuConfig(), description=f"{bus} (default motor IDs)")
    from minitaur_hil.config import load_robot_config

    cfg = load_robot_config(robot)
    spec = bus if bus is not None else (cfg.bus.spec if not cfg.is_emulated else None)
    what = spec if spec is not None else "the built-in device models (emulator robot file)"
    return CanTarget(spec, list(cfg.motors), cfg.imu, cfg.bus.bitrate, f"{cfg.name}: {what}")


@dataclass
class Connection:
    target: CanTarget
    bus: can.BusABC
    demo: DemoRobot | None
    _threads: list[threading.Thread] = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)

    def start_demo_traffic(self, rate_hz: float = 100.0) -> None:
        """Demo only: a background host polling the motors (limp) and an IMU stream, for ``bus monitor``."""
        demo = self.demo
        if demo is None:
            return
        poller_bus = open_bus(demo.spec)

        def poll() -> None:
            with MotorBus(poller_bus, demo.motor_configs, reply_timeout_s=0.02, owns_bus=True) as mb:
                while not self._stop.wait(1.0 / rate_hz):
                    mb.cycle([MotorCommand.limp()] * len(demo.motor_configs))

        t = threading.Thread(target=poll, name="demo-traffic", daemon=True)
        t.start()
        self._threads.append(t)

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)


@contextmanager
def connect(target: CanTarget, *, imu_rate_hz: float = 100.0) -> Iterator[Connection]:
    """Open the target's bus; for the demo, start the device models (and their IMU stream) first."""
    demo: DemoRobot | None = None
    if target.spec is None:
        demo = DemoRobot(motors=target.motors, imu=target.imu, step_s=None, zero_silence_s=1.0).start()
        demo.start_imu_stream(imu_rate_hz)
        bus = open_bus(demo.spec)
    else:
        bus = open_bus(target.spec)
    conn = Connection(target, bus, demo)
    try:
        yield conn
    finally:
        conn.stop()
        bus.shutdown()
        if demo is not None:
            demo.close()
            time.sleep(0)  # let the device thread see the stop flag before the channel goes away
