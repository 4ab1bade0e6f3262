"""Bus specs and transports: virtual, inproc, socketcan (where the kernel has CAN), socketcand."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
import uuid

import can
import pytest

from minitaur_hil.can.config import default_motor_configs
from minitaur_hil.can.imu import Imu
from minitaur_hil.can.motor_bus import MotorBus, MotorCommand
from minitaur_hil.can.socketcand import format_frame, parse_send
from minitaur_hil.can.spec import (
    BusSpec,
    BusSpecError,
    SocketcandServer,
    kernel_has_can,
    open_bus,
    parse_bus_spec,
)
from minitaur_hil.can.stand_rig import RigSettings, StandRig
from tests.helpers import wait_until

HAS_CAN, WHY_NO_CAN = kernel_has_can()


def test_parse_forms() -> None:
    assert parse_bus_spec("virtual:robot") == BusSpec("virtual", "robot")
    assert parse_bus_spec("inproc:x") == BusSpec("inproc", "x")
    assert parse_bus_spec("socketcan:can0") == BusSpec("socketcan", "can0")
    assert parse_bus_spec("socketcand:127.0.0.1:29536") == BusSpec("socketcand", "can0", "127.0.0.1", 29536)
    assert parse_bus_spec("socketcand:localhost:1:vcan1") == BusSpec("socketcand", "vcan1", "localhost", 1)
    assert str(parse_bus_spec("socketcand:h:5")) == "socketcand:h:5:can0"


@pytest.mark.parametrize(
    "bad",
    [
        "",
        "virtual",
        "virtual:",
        "pcan:usb1",
        "socketcand:host",
        "socketcand:h:x",
        "socketcand::5",
        "socketcand:h:70000",
        "socketcand:a:1:b:c",
    ],
)
def test_parse_errors_name_the_accepted_forms(bad: str) -> None:
    with pytest.raises(BusSpecError, match="socketcand"):
        parse_bus_spec(bad)


@pytest.mark.skipif(HAS_CAN, reason="this kernel has AF_CAN; the missing-CAN message cannot be shown")
def test_socketcan_without_kernel_support_says_what_to_do() -> None:
    with pytest.raises(BusSpecError, match=r"no SocketCAN support.*virtual:NAME.*socketcand"):
        open_bus("socketcan:vcan0")


def _vcan0_up() -> bool:
    try:
        return open_bus("socketcan:vcan0").shutdown() is None
    except (BusSpecError, OSError):
        return False


@pytest.mark.socketcan
@pytest.mark.skipif(not HAS_CAN, reason=f"kernel CAN support missing: {WHY_NO_CAN}")
def test_motor_bus_over_vcan0() -> None:
    if not _vcan0_up():
        pytest.skip("no vcan0 (modprobe vcan; ip link add dev vcan0 type vcan; ip link set up vcan0)")
    far = open_bus("socketcan:vcan0")
    bus = open_bus("socketcan:vcan0")
    from minitaur_hil.can.devices import DeviceHost, EmulatedMotor

    host = DeviceHost(far, [EmulatedMotor(c) for c in default_motor_configs()]).start()
    try:
        motors = MotorBus(bus, default_motor_configs(), reply_timeout_s=0.05)
        motors.enable()
        assert all(s.fresh for s in motors.cycle([MotorCommand.limp()] * 8))
        assert motors.disable() == []
    finally:
        host.close()
        bus.shutdown()
        far.shutdown()


def test_socketcand_unreachable_fails_fast() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # bound, never listening: connection refused
        t = time.monotonic()
        with pytest.raises(BusSpecError, match="cannot reach a socketcand server"):
            open_bus(f"socketcand:127.0.0.1:{port}")
    assert time.monotonic() - t < 5.0


def test_socketcand_wire_format() -> None:
    m = can.Message(timestamp=12.5, arbitration_id=0x8, data=bytes([0x7F, 0xFF, 0, 1]), is_extended_id=False)
    assert format_frame(m) == "< frame 008 12.500000 7FFF0001 >"
    ext = can.Message(timestamp=1.0, arbitration_id=0x1ABCDE, data=b"", is_extended_id=True)
    assert format_frame(ext) == "< frame 001ABCDE 1.000000  >"
    sent = parse_send("send 00A 3 1 ff 0")
    assert sent is not None and sent.arbitration_id == 0xA and bytes(sent.data) == b"\x01\xff\x00"
    assert not sent.is_extended_id
    assert parse_send("send 00A 4 1 2") is None and parse_send("send 800 0") is None


def test_socketcand_server_binds_loopback_and_fans_out() -> None:
    name = f"spec-{uuid.uuid4().hex[:8]}"
    local = open_bus(f"virtual:{name}")
    with SocketcandServer(f"virtual:{name}") as server:
        assert server.host == "127.0.0.1"
        raw = socket.create_connection(("127.0.0.1", server.port))
        assert raw.recv(64) == b"< hi >"  # alone in its own packet, as the python-can client requires
        raw.close()
        a, b = open_bus(server.spec), open_bus(server.spec)
        try:
            a.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
            got_local, got_b = local.recv(2.0), b.recv(2.0)
            assert got_local is not None and bytes(got_local.data) == b"\x01\x02"
            assert got_b is not None and got_b.arbitration_id == 0x123 and bytes(got_b.data) == b"\x01\x02"
            assert a.recv(0.1) is None  # no echo to the sender
            local.send(can.Message(arbitration_id=0x1ABCDE, data=b"\xaa", is_extended_id=True))
            for client in (a, b):
                got = client.recv(2.0)
                assert got is not None and got.is_extended_id and got.arbitration_id == 0x1ABCDE
        finally:
            a.shutdown()
            b.shutdown()
    local.shutdown()


def test_inproc_bus_semantics() -> None:
    a, b, c = open_bus("inproc:t"), open_bus("inproc:t"), open_bus("inproc:t", receive_own_messages=True)
    try:
        a.send(can.Message(arbitration_id=1, data=b"\x01", is_extended_id=False))
        assert a.recv(0.0) is None
        for bus in (b, c):
            got = bus.recv(0.5)
            assert got is not None and bytes(got.data) == b"\x01" and got.is_rx
        c.send(can.Message(arbitration_id=2, data=b"", is_extended_id=False))
        own = c.recv(0.5)
        assert own is not None and own.arbitration_id == 2
        b.set_filters([{"can_id": 3, "can_mask": 0x7FF, "extended": False}])
        a.send(can.Message(arbitration_id=2, data=b"", is_extended_id=False))
        a.send(can.Message(arbitration_id=3, data=b"", is_extended_id=False))
        got = b.recv(0.5)
        assert got is not None and got.arbitration_id == 3
    finally:
        for bus in (a, b, c):
            bus.shutdown()


def test_motor_bus_on_inproc() -> None:
    with StandRig(RigSettings(step_s=0.002, transport="inproc")) as robot:
        bus = open_bus(robot.spec)
        try:
            motors = MotorBus(bus, robot.motor_configs, reply_timeout_s=0.05, imu=Imu())
            motors.enable()
            for _ in range(50):
                states = motors.cycle([MotorCommand.hold(0.2, 5.0, 0.2)] * 8)
            assert all(s.fresh for s in states) and motors.stats.missing == 0
            assert motors.disable() == []
        finally:
            bus.shutdown()


def test_cross_process_socketcand() -> None:
    """A separate process serves the device models; this one drives them through python-can's client."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "minitaur_hil", "bus", "serve", "--port", "0", "--duration-s", "60"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert "serving" in line and "socketcand:127.0.0.1:" in line, line + (
            proc.stderr.read() if proc.stderr else ""
        )
        bus = open_bus(line.strip().rsplit(" as ", 1)[-1])
        try:
            motors = MotorBus(bus, default_motor_configs(), reply_timeout_s=0.2, imu=Imu())
            motors.enable()

            # the served rig runs its physics on the wall clock: hold until the joints have settled there
            def settled() -> bool:
                states = motors.cycle([MotorCommand.hold(0.1, 5.0, 0.2)] * 8)
                return all(s.fresh for s in states) and [round(s.q, 1) for s in states] == [0.1] * 8

            wait_until(settled, 10.0, what="the served motors to settle at 0.1 rad", interval_s=0.002)
            assert motors.imu is not None and motors.imu.latest().fresh
            assert motors.disable() == []
        finally:
            bus.shutdown()
    finally:
        proc.terminate()
        proc.wait(timeout=10)


@pytest.mark.hardware
def test_real_motors_answer_a_limp_command() -> None:
    """On the bench (MINITAUR_HW=1): every default-configured motor on MINITAUR_HIL_BUS answers."""
    import os

    bus = open_bus(os.environ.get("MINITAUR_HIL_BUS", "socketcan:can0"))
    try:
        motors = MotorBus(bus, default_motor_configs(), reply_timeout_s=0.01, imu=Imu())
        states = motors.cycle([MotorCommand.limp()] * 8)
        assert [s.name for s in states if not s.fresh] == []
    finally:
        bus.shutdown()
