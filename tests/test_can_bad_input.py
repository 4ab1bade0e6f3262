"""Bad input on the bus is counted, never raised, never turned into a wrong state (issue 2, point 10)."""

from __future__ import annotations

import random
import socket
import time
from collections.abc import Iterator
from typing import Any

import can
import pytest

from minitaur_hil.can.imu import Imu
from minitaur_hil.can.motor_bus import MotorBus, MotorCommand
from minitaur_hil.can.spec import SocketcandServer, open_bus
from minitaur_hil.can.stand_rig import RigSettings, StandRig
from tests.helpers import wait_until

TIMEOUT = 0.03
LIMP = [MotorCommand.limp()] * 8


@pytest.fixture
def rig() -> Iterator[tuple[StandRig, MotorBus, can.BusABC]]:
    """Devices without dynamics, the MotorBus, and a third node on the bus that injects frames."""
    robot = StandRig(RigSettings(physics=False)).start()
    bus = open_bus(robot.spec)
    injector = open_bus(robot.spec)
    motors = MotorBus(bus, robot.motor_configs, reply_timeout_s=TIMEOUT, imu=Imu())
    for i, m in enumerate(robot.motors):
        m.set_measured(0.1 * i, 0.0, 0.0)
    try:
        yield robot, motors, injector
    finally:
        motors.close()
        injector.shutdown()
        bus.shutdown()
        robot.close()


def truth(robot: StandRig) -> list[float]:
    """Joint-side positions the device models report (direction applied, offset 0)."""
    return [m.config.direction * m.measured[0] for m in robot.motors]


def test_wrong_dlc_replies_are_counted_and_stale(rig: Any) -> None:
    robot, motors, _ = rig
    motors.cycle(LIMP)
    robot.motors[1].faults.corrupt = "dlc"
    states = motors.cycle(LIMP)
    assert motors.stats.bad_dlc == 1 and not states[1].fresh
    assert states[1].q == pytest.approx(0.1 * robot.motor_configs[1].direction, abs=1e-3)  # last good value


def test_wrong_motor_id_in_byte_0(rig: Any) -> None:
    robot, motors, injector = rig
    robot.motors[2].faults.corrupt = "motor_id"
    states = motors.cycle(LIMP)
    assert motors.stats.wrong_motor_id == 1 and not states[2].fresh
    # a reply naming a motor that exists but arriving on another motor's reply ID is not accepted either
    injector.send(
        can.Message(arbitration_id=0x123, data=bytes([8, 0, 0, 0, 0, 0, 0, 0]), is_extended_id=False)
    )
    motors.cycle(LIMP)
    assert motors.stats.unknown_id == 1


def test_unknown_ids_error_frames_remote_and_extended(rig: Any) -> None:
    robot, motors, injector = rig
    injector.send(can.Message(arbitration_id=0x7AB, data=b"\x01\x02", is_extended_id=False))
    injector.send(can.Message(arbitration_id=0x1ABCDE, data=b"\x08" * 8, is_extended_id=True))
    injector.send(can.Message(arbitration_id=0, is_remote_frame=True, dlc=8, is_extended_id=False))
    injector.send(can.Message(is_error_frame=True, arbitration_id=0x20000004, data=b"\x00" * 8))
    states = motors.cycle(LIMP)
    s = motors.stats
    assert s.error_frames == 1 and s.unknown_id == 3
    assert all(st.fresh for st in states)
    assert [st.q for st in states] == pytest.approx(truth(robot), abs=1e-3)
    assert robot.host.counters.error_frames == 1 and robot.host.counters.extended_or_remote == 2


def test_burst_of_random_frames_never_crashes_or_corrupts_state(rig: Any) -> None:
    robot, motors, injector = rig
    rng = random.Random(1234)
    motors.cycle(LIMP)
    for _ in range(40):
        for _ in range(25):
            dlc = rng.randint(0, 8)
            data = bytes(rng.getrandbits(8) for _ in range(dlc))
            if dlc == 8 and data[0] in range(8, 16):
                # A frame with a motor's ID in byte 0 and the right length is indistinguishable from a
                # reply on a wire without CRC errors; a real bus's CRC rejects random corruption before it
                # reaches the host. Those are covered by test_random_reply_bytes_rejected.
                data = bytes((0x55,)) + data[1:]
            injector.send(
                can.Message(
                    arbitration_id=rng.choice([0, 0, 5, 8, 9, 0x11, 0x22, 0x32, rng.randint(0, 0x7FF)]),
                    data=data,
                    is_extended_id=False,
                )
            )
        states = motors.cycle(LIMP)
        assert [st.q for st in states] == pytest.approx(truth(robot), abs=1e-3)
    assert motors.stats.bad_input() > 0 and motors.stats.implausible == 0
    imu = motors.imu
    assert imu is not None and imu.counters.bad_dlc > 0
    for _ in range(3):
        states = motors.cycle(LIMP)
    assert all(st.fresh for st in states)


def test_random_reply_bytes_rejected(rig: Any) -> None:
    """Random reply bytes: counted; a frame that happens to look valid is only taken if the motor could
    have moved there (2 x v_max x time since its last reply); the true state returns with the next reply."""
    robot, motors, _ = rig
    motors.cycle(LIMP)
    robot.motors[4].faults.corrupt = "random"
    for _ in range(30):
        motors.cycle(LIMP)  # never raises
    assert motors.stats.bad_input() > 0
    robot.motors[4].faults.corrupt = None
    for _ in range(3):
        states = motors.cycle(LIMP)
    assert all(st.fresh for st in states)
    assert [st.q for st in states] == pytest.approx(truth(robot), abs=1e-3)


def test_device_host_counts_bad_frames_on_motor_ids(rig: Any) -> None:
    robot, motors, injector = rig
    injector.send(can.Message(arbitration_id=8, data=b"\x01\x02\x03", is_extended_id=False))
    motors.cycle(LIMP)
    assert robot.motors[0].counters.bad_dlc == 1
    assert motors.stats.missing == 0


class BrokenBus(can.BusABC):
    """A bus whose adapter fails: every send and receive raises (unplugged USB adapter)."""

    def __init__(self) -> None:
        super().__init__(channel="broken")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanOperationError("adapter gone")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        raise can.CanOperationError("adapter gone")


def test_cycle_never_raises_on_a_failing_adapter() -> None:
    from minitaur_hil.can.config import default_motor_configs

    with BrokenBus() as bus:
        motors = MotorBus(bus, default_motor_configs(), reply_timeout_s=0.001)
        states = motors.cycle(LIMP)
        assert not any(s.fresh for s in states)
        assert motors.stats.send_errors == 8 and motors.stats.recv_errors >= 1
        assert motors.disable() == [m.name for m in default_motor_configs()]


def test_wrong_number_of_commands_is_counted(rig: Any) -> None:
    _, motors, _ = rig
    states = motors.cycle(LIMP[:5])
    assert len(states) == 8 and motors.stats.invalid_commands == 3


def test_socketcand_server_survives_malformed_clients() -> None:
    robot = StandRig(RigSettings(physics=False)).start()
    with SocketcandServer(robot.spec) as server:
        raw = socket.create_connection(("127.0.0.1", server.port))
        assert raw.recv(64) == b"< hi >"
        raw.sendall(b"< send 008 8 0 0 0 0 0 0 0 0 >")  # before rawmode: refused
        raw.sendall(b"< open can0 >")
        assert raw.recv(64) == b"< ok >"
        raw.sendall(b"< rawmode >")
        assert raw.recv(64) == b"< ok >"
        raw.sendall(
            b"garbage < send zz 8 1 >< send 008 9 0 0 0 0 0 0 0 0 0 >< send 008 2 1 >< bogus >"
            + b"<"
            + b"x" * 5000
        )
        wait_until(
            lambda: server.counters.malformed >= 4 and server.counters.unknown_commands >= 1,
            what="the server to parse all of it",
        )
        assert server.counters.unknown_commands == 1
        raw.close()
        bus = open_bus(server.spec)
        try:
            motors = MotorBus(bus, robot.motor_configs, reply_timeout_s=0.2)
            assert all(s.fresh for s in motors.cycle(LIMP))
        finally:
            bus.shutdown()
    robot.close()


def test_a_failing_after_send_hook_is_counted(rig: Any) -> None:
    _, motors, _ = rig

    def broken() -> None:
        raise RuntimeError("physics exploded")

    motors.after_send = broken
    states = motors.cycle(LIMP)
    assert motors.stats.after_send_errors == 1
    assert all(s.fresh for s in states)  # the threaded devices still answered


def test_one_outlier_is_rejected_and_a_confirmed_jump_is_taken(rig: Any) -> None:
    robot, _, _ = rig
    clock = [100.0]  # the host clock stands still: the plausibility bound is exactly its 0.2 rad margin
    bus = open_bus(robot.spec)
    try:
        motors = MotorBus(bus, robot.motor_configs, reply_timeout_s=TIMEOUT, clock=lambda: clock[0])
        motors.cycle(LIMP)
        dev = robot.motors[6]
        q0 = dev.measured[0]
        dev.set_measured(q0 + 5.0, 0.0, 0.0)  # 5 rad at once: no motor gets there between two replies
        states = motors.cycle(LIMP)
        assert motors.stats.implausible == 1 and not states[6].fresh
        assert states[6].q_motor == pytest.approx(q0, abs=1e-3)
        states = motors.cycle(LIMP)  # the same position again: the motor really is there
        assert states[6].fresh and states[6].q_motor == pytest.approx(q0 + 5.0, abs=1e-3)
    finally:
        bus.shutdown()


def test_a_client_that_never_reads_is_dropped_and_never_stalls_the_relay(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """Issue 14.12: one stalled client (connected, in rawmode, never reading) froze the relay: ``sendall``
    blocked the bus thread, and every other client saw "no reply". It is now dropped, and the other client
    gets every reply meanwhile."""
    robot = StandRig(RigSettings(physics=False)).start()
    flood = open_bus(
        robot.spec
    )  # a node on the relayed bus: traffic for the stalled client to fall behind on
    try:
        small = {"client_backlog_bytes": 32 * 1024, "client_stall_s": 0.5, "client_sndbuf_bytes": 16 * 1024}
        with SocketcandServer(robot.spec, **small) as server:
            stalled = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            stalled.connect(("127.0.0.1", server.port))
            stalled.settimeout(2.0)
            stalled.sendall(b"< open can0 >< rawmode >")
            greeting = b""
            while greeting.count(b">") < 3:  # < hi >< ok >< ok >: in rawmode now; from here on it never reads
                greeting += stalled.recv(64)
            bus = open_bus(server.spec)
            try:
                motors = MotorBus(bus, robot.motor_configs, reply_timeout_s=0.5)
                frame = can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False)
                deadline = time.monotonic() + 20.0
                rounds = 0
                while server.counters.dropped_clients == 0:
                    assert time.monotonic() < deadline, "the stalled client was never dropped"
                    for _ in range(300):
                        flood.send(frame)
                    states = motors.cycle(LIMP)
                    assert all(s.fresh for s in states), f"no replies in round {rounds}"
                    rounds += 1
                assert all(s.fresh for s in motors.cycle(LIMP))
                assert server.counters.dropped_clients == 1
                assert f"dropped client 127.0.0.1:{stalled.getsockname()[1]}" in caplog.text
            finally:
                bus.shutdown()
            stalled.close()
    finally:
        flood.shutdown()
        robot.close()
