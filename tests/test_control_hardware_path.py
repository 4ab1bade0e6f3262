"""The hardware path of ``open_robot`` (mode = "hardware") without hardware: the bus is a socketcand server on
loopback bridging to a real-time device-model robot on a stand (the light rig, StandRig), mocap is a NatNet server streaming a
fixed pose, and the calibration is a file on disk. Checks the wiring (calibration applied, MotorBus on a real
transport, mocap URL, real-time clock) and that the pre-flight reads everything back."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from minitaur_hil.can.config import default_motor_configs
from minitaur_hil.can.socketcand import SocketcandServer
from minitaur_hil.can.stand_rig import RigSettings, StandRig
from minitaur_hil.config import load_robot_config
from minitaur_hil.control.clock import RealTimeClock
from minitaur_hil.control.loop import ControlLoop
from minitaur_hil.control.opened_robot import open_robot
from minitaur_hil.control.preflight import run_preflight
from minitaur_hil.mocap.natnet_faults import NatNetFaults
from minitaur_hil.resources import data_dir
from minitaur_hil.safety.reasons import ReasonCode
from tests.helpers import loopback_bench


def test_hardware_session_and_preflight(bench: Path) -> None:
    config = load_robot_config(bench)
    assert config.mode == "hardware" and config.rates.bus_hz == 200.0
    with open_robot(config) as robot:
        assert not robot.is_emulated and isinstance(robot.clock, RealTimeClock)
        assert robot.calibration_source.endswith("robot-cal.toml")
        with pytest.raises(RuntimeError, match="operator"):
            robot.reset_robot()
        report = run_preflight(robot)
        rows = {row.name: row for row in report.rows}
        assert rows["motors reply"].ok, rows["motors reply"].detail
        assert rows["joint angles in limits"].ok  # the rig stands at 2.0 rad
        assert rows["mocap live"].ok and rows["inside workspace"].ok
        assert rows["command rate vs motor watchdog"].ok  # 200 Hz bus
        assert "robot-cal.toml" in rows["calibration loaded"].detail


def _stand_from_the_first_pose(robot_file: Path) -> None:
    config = load_robot_config(robot_file)
    with open_robot(config) as robot:
        loop = ControlLoop(config, robot.io, robot.clock)
        result = loop.stand(duration_s=0.3)
        # Real time on a shared CPU: a stall long enough for a bus or IMU timeout is possible (and then correctly
        # ends the stand); whatever ended it, the motors must end disabled, confirmed. A missing first pose is not
        # such a stall: opening waits for the body's pose, so the stand never starts without one.
        timing_trips = {ReasonCode.CAN_TIMEOUT, ReasonCode.IMU_TIMEOUT}
        assert result.reason is ReasonCode.TIME_LIMIT or result.reason in timing_trips, result.event
        assert result.safe_stop is not None and result.safe_stop.confirmed
        assert loop.status is not None and loop.status.pose is not None and loop.status.pose.tracked


def test_stand_over_the_hardware_path(bench: Path) -> None:
    _stand_from_the_first_pose(bench)


def test_stand_waits_for_the_body_to_be_named(tmp_path: Path) -> None:
    """Frames stream before the server's model definitions name their bodies (here the first two requests go
    unanswered, ~1 s): the robot opened on the first frame alone started the stand without a pose of the body
    and tripped ``mocap_stale`` at once."""
    with loopback_bench(tmp_path, NatNetFaults(modeldef_unanswered=2)) as robot_file:
        _stand_from_the_first_pose(robot_file)


@pytest.fixture
def two_bus_bench(tmp_path: Path) -> Iterator[tuple[Path, list[StandRig]]]:
    configs = default_motor_configs()
    left = StandRig(RigSettings(motors=configs[:4], pose=2.0)).start()
    right = StandRig(RigSettings(motors=configs[4:], pose=2.0)).start()
    servers = [SocketcandServer(f"virtual:{rig.channel}").start() for rig in (left, right)]
    calibration = tmp_path / "robot-cal.toml"
    shipped = data_dir("calibration").joinpath("emulated.toml").read_text()
    # A calibration names its robot, and only that robot may use it.
    calibration.write_text(
        shipped.replace('robot = "emulated-minitaur"', 'robot = "two-bus-bench"', 1), encoding="utf-8"
    )
    names = [[c.name for c in configs[:4]], [c.name for c in configs[4:]]]
    robot = tmp_path / "robot.toml"
    robot.write_text(
        f"""
name = "two-bus-bench"
mode = "hardware"
calibration = "robot-cal.toml"
[mocap]
required = false
[rates]
bus_multiple = 4
[gains]
stand_ramp_s = 0.1
[safestop]
damping_s = 0.1
[safety]
can_timeout_cycles = 20
imu_timeout_s = 0.5
overrun_streak = 1000
[[buses]]
name = "left"
spec = "{servers[0].spec}"
motors = {names[0]!r}
imu = true
reply_timeout_s = 0.05
[[buses]]
name = "right"
spec = "{servers[1].spec}"
motors = {names[1]!r}
imu = false
reply_timeout_s = 0.05
""".replace("'", '"'),
        encoding="utf-8",
    )
    try:
        yield robot, [left, right]
    finally:
        for server in servers:
            server.close()
        left.close()
        right.close()


def test_two_buses(two_bus_bench: tuple[Path, list[StandRig]]) -> None:
    path, rigs = two_bus_bench
    config = load_robot_config(path)
    assert [b.name for b in config.buses] == ["left", "right"] and config.bus.name == "left"
    with open_robot(config) as robot:
        assert len(robot.motor_buses) == 2
        report = run_preflight(robot)
        rows = {row.name: row for row in report.rows}
        assert rows["motors reply"].ok and "8/8" in rows["motors reply"].detail
        assert rows["bus load left"].ok and rows["bus load right"].ok
        loop = ControlLoop(config, robot.io, robot.clock)
        result = loop.stand(duration_s=0.2)
        timing_trips = {ReasonCode.CAN_TIMEOUT, ReasonCode.IMU_TIMEOUT}
        assert result.reason is ReasonCode.TIME_LIMIT or result.reason in timing_trips, result.event
        assert result.safe_stop is not None and result.safe_stop.confirmed
    assert not any(rig.any_enabled() for rig in rigs)
