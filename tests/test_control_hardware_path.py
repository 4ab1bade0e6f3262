"""The hardware path of ``open_robot`` (mode = "hardware") without hardware: the bus is a socketcand server on
loopback bridging to a real-time device-model robot on a stand (StandRig), mocap is a NatNet server streaming a
fixed pose, and the calibration is a file on disk. Checks the wiring (calibration applied, MotorBus on a real
transport, mocap URL, real-time clock) and that the pre-flight reads everything back."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from minitaur_hil.can.socketcand import SocketcandServer
from minitaur_hil.config import load_robot_config
from minitaur_hil.control.clock import RealTimeClock
from minitaur_hil.control.preflight import run_preflight
from minitaur_hil.control.session import open_robot
from minitaur_hil.control.stand_rig import StandRig
from minitaur_hil.mocap.natnet_server import NatNetServer
from minitaur_hil.mocap.sample import RigidBodyPose
from minitaur_hil.resources import data_dir


@pytest.fixture
def bench(tmp_path: Path) -> Iterator[Path]:
    rig = StandRig(0.005, realtime=True)
    server = SocketcandServer(f"virtual:{rig.channel}").start()
    natnet = NatNetServer(
        rate_hz=100.0, pose_provider=lambda: [RigidBodyPose(1, "minitaur", (0.1, 0.0, 0.18), (0, 0, 0, 1))]
    )
    natnet.start()
    calibration = tmp_path / "robot-cal.toml"
    calibration.write_text(data_dir("calibration").joinpath("emulated.toml").read_text(), encoding="utf-8")
    robot = tmp_path / "robot.toml"
    robot.write_text(
        f"""
name = "loopback-bench"
mode = "hardware"
calibration = "robot-cal.toml"
[bus]
spec = "{server.spec}"
reply_timeout_s = 0.05
[mocap]
url = "{natnet.url}"
[rates]
bus_multiple = 4
""",
        encoding="utf-8",
    )
    try:
        yield robot
    finally:
        natnet.close()
        server.close()
        rig.close()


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
