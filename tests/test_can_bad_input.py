"""Bad input on the bus is counted, never raised, never turned into a wrong state (issue 2, point 10)."""

from __future__ import annotations

import random
import socket
import threading
import time
import uuid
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


def _rawmode_client(port: int) -> socket.socket:
    raw = socket.create_connection(("127.0.0.1", port), timeout=5.0)
    raw.sendall(b"< open can0 >< rawmode >")
    greeting = b""
    while greeting.count(b">") < 3:  # < hi >< ok >< ok >
        greeting += raw.recv(64)
    return raw


def test_socketcand_server_refuses_ids_outside_socketcands_grammar() -> None:
    """Issue 25.9: `< send -5 1 00 >` was relayed to the other clients (and put on the bus) as 0x7FB, and
    `0x123` or `1_2_3` were read as extended ids. Only 3 hex digits (≤ 0x7FF) or 8 (≤ 0x1FFFFFFF) are ids."""
    name = f"virtual:{uuid.uuid4().hex}"
    local = open_bus(name)
    try:
        with SocketcandServer(name) as server:
            sender, listener = _rawmode_client(server.port), _rawmode_client(server.port)
            hostile = [
                b"-5",
                b"-05",
                b"0x123",
                b"1_2_3",
                b"+12",
                b"12",
                b"800",
                b"20000000",
                b"0001234",
                b" 12 3",
            ]
            for ident in hostile:
                sender.sendall(b"< send " + ident + b" 1 00 >")
            sender.sendall(b"< send 123 1 1_0 >< send 123 1 0x1 >< send 123 -1 >")  # bytes and DLC too
            sender.sendall(b"< send 123 1 AA >< send 1ABCDEF0 0 >")  # the two valid ones, last
            wait_until(
                lambda: server.counters.malformed >= len(hostile) + 3 and server.counters.from_clients >= 2,
                what="the server to read all of it",
            )
            assert (server.counters.malformed, server.counters.from_clients) == (len(hostile) + 3, 2)
            listener.settimeout(5.0)
            relayed = b""
            while relayed.count(b">") < 2:
                relayed += listener.recv(4096)
            bodies = [part.split("<", 1)[1].split() for part in relayed.decode().split(">") if part.strip()]
            assert [body[:2] + body[3:] for body in bodies] == [["frame", "123", "AA"], ["frame", "1ABCDEF0"]]
            on_bus = [local.recv(timeout=5.0) for _ in range(2)]
            assert [(m.arbitration_id, m.is_extended_id) for m in on_bus if m] == [
                (0x123, False),
                (0x1ABCDEF0, True),
            ]
            assert local.recv(timeout=0.1) is None
            sender.close()
            listener.close()
    finally:
        local.shutdown()


class HostileSocketcandServer:
    """A socketcand server that completes the handshake, then sends whatever the test gives it."""

    def __init__(self) -> None:
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.conn: socket.socket | None = None
        self._greeted = threading.Event()
        self._thread = threading.Thread(target=self._handshake, daemon=True)
        self._thread.start()

    def _handshake(self) -> None:
        self.listener.settimeout(10.0)
        while self.conn is None:  # a client may probe with a connection it closes at once: take the next
            conn, _ = self.listener.accept()
            conn.settimeout(10.0)
            conn.sendall(b"< hi >")
            seen = b""
            for command in (b"< open can0 >", b"< rawmode >"):
                while command not in seen and (chunk := conn.recv(256)):
                    seen += chunk
                if command not in seen:
                    break
                conn.sendall(b"< ok >")
            else:
                self.conn = conn
        self._greeted.set()

    def send(self, text: bytes) -> None:
        assert self._greeted.wait(10.0) and self.conn is not None
        self.conn.sendall(text)

    def close(self) -> None:
        if self.conn is not None:
            self.conn.close()
        self.listener.close()


def test_socketcand_client_refuses_ids_outside_socketcands_grammar_and_keeps_reading() -> None:
    """Issue 25.9, the client side: python-can's client read `< frame -05 .. >` as id -5 and `0x123` as an
    extended id, and one unparsable frame failed every receive after it. Ours counts and skips them."""
    server = HostileSocketcandServer()
    try:
        bus = open_bus(f"socketcand:127.0.0.1:{server.port}")
        try:
            hostile = [b"-05", b"0x123", b"1_2_3", b"+12", b"12", b"zz", b"800", b"20000000", b"0001234"]
            server.send(b"".join(b"< frame " + ident + b" 1.000000 00 >" for ident in hostile))
            server.send(b"< frame 123 1.0 0 >< frame 123 x.5 00 >< frame 123 1.0 001122334455667788 >")
            server.send(b"< frame 123 1.000000 0102 >")
            got = bus.recv(timeout=5.0)
            assert got is not None
            assert (got.arbitration_id, got.is_extended_id, bytes(got.data)) == (0x123, False, b"\x01\x02")
            assert getattr(bus, "malformed", None) == len(hostile) + 3
            server.send(b"< frame 1ABCDEF0 2.500000  >")  # and it goes on reading
            got = bus.recv(timeout=5.0)
            assert got is not None and (got.arbitration_id, got.is_extended_id, got.timestamp) == (
                0x1ABCDEF0,
                True,
                2.5,
            )
            assert bus.recv(timeout=0.05) is None
            with pytest.raises(ValueError, match="does not fit"):  # never masked into another id
                bus.send(can.Message(arbitration_id=-5, data=b"\x00", is_extended_id=False))
        finally:
            bus.shutdown()
    finally:
        server.close()
