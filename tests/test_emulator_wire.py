"""The emulator on the wire: the drivers' MotorBus and Imu and a NatNet tap see a robot that stands, in
lockstep with sim time, and every fault knob shows up in the frames."""

from __future__ import annotations

import itertools
import json
import math
import socket
import threading
import time
import uuid
from collections.abc import Iterator
from typing import Any

import can
import pytest

from minitaur_hil.can.config import default_motor_configs
from minitaur_hil.can.imu import Imu
from minitaur_hil.can.motor_bus import MotorBus, MotorCommand
from minitaur_hil.can.spec import open_bus
from minitaur_hil.emulator import Emulator, EmulatorConfig
from minitaur_hil.emulator.control_channel import MAX_CONNECTIONS, ControlClient, ControlError, ControlServer
from minitaur_hil.mocap.natnet_frame import FrameLayout, FrameOfData, decode_frame
from minitaur_hil.mocap.natnet_messages import MessageId, packet, split_packet
from minitaur_hil.mocap.sample import MocapSample
from minitaur_hil.mocap.urls import open_source
from tests.helpers import wait_until

HOLD = [MotorCommand.hold(math.pi / 2, 8.6, 0.13)] * 8
PERIOD = 0.02


def make(**kw: object) -> Emulator:
    kw.setdefault("can", f"virtual:{uuid.uuid4().hex}")  # unique per test: parallel runs never collide
    return Emulator(EmulatorConfig(**kw))  # type: ignore[arg-type]


class Rig:
    """An emulator with the robot side attached: MotorBus + Imu on the same virtual bus, and a raw tap."""

    def __init__(self, emu: Emulator, threaded: bool, reply_timeout_s: float = 0.05) -> None:
        self.emu = emu
        self.bus = open_bus(emu.can_spec)
        self.tap = open_bus(emu.can_spec)  # sees every frame on the channel, like candump
        self.imu = Imu(emu.config.imu)
        self.motors = MotorBus(
            self.bus,
            default_motor_configs(),
            reply_timeout_s=reply_timeout_s,
            imu=self.imu,
            after_send=None if threaded else emu.poll,
        )

    def tapped(self) -> list[can.Message]:
        out = []
        while (msg := self.tap.recv(timeout=0.0)) is not None:
            out.append(msg)
        return out

    def close(self) -> None:
        self.motors.close()
        self.tap.shutdown()
        self.bus.shutdown()


@pytest.fixture(scope="module")
def rig() -> Iterator[Rig]:
    emu = make(serve_in_thread=False).start()
    r = Rig(emu, threaded=False)
    r.motors.enable()
    yield r
    r.close()
    emu.close()


@pytest.fixture(autouse=True)
def _clean_faults(request: pytest.FixtureRequest) -> Iterator[None]:
    yield
    if "rig" in request.fixturenames:
        request.getfixturevalue("rig").emu.clear_faults()


class NatNetTap:
    """A bare unicast NatNet client: NAT_CONNECT, then every NAT_FRAMEOFDATA decoded as it is on the wire."""

    def __init__(self, command_port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.5)
        self.sock.sendto(packet(MessageId.CONNECT), ("127.0.0.1", command_port))
        message_id, _ = split_packet(self.sock.recv(65536))
        assert message_id == MessageId.SERVER_INFO

    def frames(self) -> list[FrameOfData]:
        self.sock.settimeout(0.05)
        out: list[FrameOfData] = []
        while True:
            try:
                message_id, payload = split_packet(self.sock.recv(65536))
            except TimeoutError:
                return out
            if message_id == MessageId.FRAMEOFDATA:
                out.append(decode_frame(payload, FrameLayout.V41))

    def close(self) -> None:
        self.sock.close()


# ------------------------------------------------------------------------------------------- lockstep


def flushed_time(emu: Emulator) -> float:
    """Sim time once the period the last full set commanded has run (lockstep runs it before the next frame
    is handled, or on ``flush``)."""
    emu.flush()
    assert not emu.step_pending
    return emu.sim_time


def test_motor_bus_stands_the_robot_and_reads_the_physics_angles(rig: Rig) -> None:
    t0 = flushed_time(rig.emu)
    for _ in range(50):
        states = rig.motors.cycle(HOLD)
    assert rig.emu.step_pending  # this cycle's period runs when the next cycle polls
    # Joint side on the bus == the physics' direction-corrected joint frame (16-bit position resolution),
    # as of the replies: the state before the pending period.
    measured = [s.q for s in states]
    assert measured == pytest.approx(list(rig.emu.world.q), abs=1e-3)
    assert all(s.fresh for s in states)
    assert all(s.temperature is not None and 25.0 <= s.temperature < 40.0 for s in states)  # 8-byte replies
    assert flushed_time(rig.emu) == pytest.approx(t0 + 50 * PERIOD)
    assert measured == pytest.approx([math.pi / 2] * 8, abs=0.1)
    assert 0.14 < rig.emu.world.base_pose()[0][2] < 0.18


def test_imu_sample_time_is_sim_time(rig: Rig) -> None:
    for _ in range(3):
        rig.motors.cycle(HOLD)
    sample = rig.imu.latest()
    assert sample.fresh
    assert sample.t_sample is not None
    # The IMU frames of the previous period precede this cycle's replies: their sample time is the sim time
    # at which this cycle's replies were packed.
    assert sample.t_sample == pytest.approx(rig.emu.sim_time, abs=2e-4)
    roll, pitch, _, _ = rig.emu.world.imu()
    assert sample.roll == pytest.approx(roll, abs=0.01) and sample.pitch == pytest.approx(pitch, abs=0.01)


def test_physics_waits_for_a_full_set_of_commands(rig: Rig) -> None:
    rig.motors.cycle(HOLD)
    t0 = flushed_time(rig.emu)
    raw = rig.motors._encode(0, HOLD[0])  # the bus's own frame builder
    for cfg in default_motor_configs()[:7]:
        rig.bus.send(can.Message(arbitration_id=cfg.can_id, data=raw, is_extended_id=False))
    assert flushed_time(rig.emu) == t0  # seven motors commanded: nothing moves
    rig.bus.send(
        can.Message(arbitration_id=default_motor_configs()[7].can_id, data=raw, is_extended_id=False)
    )
    rig.emu.poll()
    assert rig.emu.step_pending and rig.emu.sim_time == t0
    assert flushed_time(rig.emu) == pytest.approx(t0 + PERIOD)
    rig.tapped()
    rig.motors.cycle(HOLD)  # resynchronise the bus's reply bookkeeping


@pytest.mark.parametrize("threaded", [False, True])
def test_replies_are_read_before_the_physics_they_precede(threaded: bool) -> None:
    """A limp robot falls between lockstep periods; the bus's 'how far can a joint move since the last
    reply' check must still accept every reply, and enabling afterwards must work."""
    with make(serve_in_thread=threaded, natnet=False) as emu:
        r = Rig(emu, threaded=threaded, reply_timeout_s=0.5)
        try:
            for _ in range(5):
                r.motors.cycle([MotorCommand.limp()] * 8)
            r.motors.enable(timeout_s=0.5)
            assert r.motors.stats.implausible == 0
            assert emu.world.base_pose()[0][2] < 0.13  # it did fall while limp
        finally:
            r.close()


def test_natnet_streams_y_up_at_120_hz_of_sim_time(rig: Rig) -> None:
    assert rig.emu.natnet is not None
    tap = NatNetTap(rig.emu.natnet.command_port)
    try:
        t0 = rig.emu.sim_time
        for _ in range(30):
            rig.motors.cycle(HOLD)
        frames = tap.frames()
    finally:
        tap.close()
    stamps = [f.timestamp for f in frames]
    assert len(frames) == pytest.approx(30 * PERIOD * 120, abs=2)
    assert all(t0 <= t <= rig.emu.sim_time + 1e-9 for t in stamps)
    gaps = [b - a for a, b in itertools.pairwise(stamps)]
    assert all(0.007 < g < 0.0095 for g in gaps)  # 1/120 s, on the 1 ms sim grid
    (x, y, z), _ = rig.emu.world.base_pose()
    body = frames[-1].rigid_bodies[0]
    assert body.tracked
    assert body.y == pytest.approx(z, abs=2e-3)  # height is +Y on the wire, as Motive sends it
    assert body.z == pytest.approx(-y, abs=2e-3)
    assert body.x == pytest.approx(x, abs=2e-3)


def test_natnet_client_reads_the_base_pose_in_z_up(rig: Rig) -> None:
    url = rig.emu.natnet_url
    assert url is not None and url.startswith("natnet://127.0.0.1:")
    with open_source(url) as source:
        deadline = time.monotonic() + 5.0
        while source.latest("minitaur") is None and time.monotonic() < deadline:
            rig.motors.cycle(HOLD)
        for _ in range(5):
            rig.motors.cycle(HOLD)
        # a frame sent during those cycles: stamped (sim time) within a frame period of now
        since = rig.emu.sim_time - 1.5 / rig.emu.config.natnet_rate_hz

        def recent() -> MocapSample | None:
            latest = source.latest("minitaur")
            fresh = latest is not None and latest.t_mocap is not None and latest.t_mocap >= since
            return latest if fresh else None

        sample = wait_until(recent, what="a mocap frame from the last cycles")
    assert sample.tracked
    pos, _ = rig.emu.world.base_pose()
    assert sample.pos == pytest.approx(pos, abs=0.01)
    # Stamped with the sim time it was sent at: at most 1.5 frame periods old (``since``), never ahead.
    assert sample.t_mocap is not None and since <= sample.t_mocap <= rig.emu.sim_time + 1e-9


# ------------------------------------------------------------------------------------------- faults


def test_fault_drop_replies_and_silent_motor(rig: Rig) -> None:
    missing = dict(rig.motors.stats.missing_by_motor)
    rig.emu.set_fault("drop_replies", 3, motor="FL-L")
    rig.emu.set_fault("silent", True, motor=7)
    t0 = flushed_time(rig.emu)
    for _ in range(5):
        states = rig.motors.cycle(HOLD)
    after = rig.motors.stats.missing_by_motor
    assert after["FL-L"] - missing["FL-L"] == 3
    assert after["BR-R"] - missing["BR-R"] == 5
    assert after["FR-L"] == missing["FR-L"]
    assert not states[7].fresh and states[0].fresh
    assert flushed_time(rig.emu) == pytest.approx(t0 + 5 * PERIOD)  # a silent motor still takes its command


def test_fault_drop_rate_imu_drop_next_and_mocap_drop_rate(rig: Rig) -> None:
    assert rig.emu.natnet is not None
    tap = NatNetTap(rig.emu.natnet.command_port)
    try:
        rig.motors.cycle(HOLD)
        tap.frames()
        missing = rig.motors.stats.missing_by_motor["FR-L"]
        rig.emu.set_fault("drop_rate", 1.0, motor="FR-L")
        rig.emu.set_fault("mocap_drop_rate", 0.5)
        rig.tapped()
        rig.emu.set_fault("imu_drop_next", 2)
        for _ in range(12):
            rig.motors.cycle(HOLD)
        frames = tap.frames()
        sample_id = rig.emu.config.imu.sample_time_id
        imu_samples = [m for m in rig.tapped() if m.arbitration_id == sample_id]
    finally:
        tap.close()
    assert rig.motors.stats.missing_by_motor["FR-L"] - missing == 12
    assert len(imu_samples) == 12 - 2  # one sample per lockstep period, the first two never sent
    numbers = [f.frame_number for f in frames]
    expected = round(12 * PERIOD * 120)
    assert 0 < len(numbers) < expected - 3  # about half of the 120 Hz frames went missing
    assert numbers[-1] - numbers[0] + 1 > len(numbers)  # gaps in the frame numbers, as a client sees them


def test_fault_corrupt_replies(rig: Rig) -> None:
    rig.tapped()
    rig.emu.set_fault("corrupt", "dlc", motor="BL-L")
    before = rig.motors.stats.bad_dlc
    rig.motors.cycle(HOLD)
    replies = [m for m in rig.tapped() if m.arbitration_id == 0]
    assert sorted(m.dlc for m in replies) == [4] + [8] * 7
    assert rig.motors.stats.bad_dlc == before + 1
    rig.emu.set_fault("corrupt", "motor_id", motor="BL-L")
    stats = rig.motors.stats
    before = stats.wrong_motor_id + stats.duplicate
    states = rig.motors.cycle(HOLD)
    ids = [m.data[0] for m in rig.tapped() if m.arbitration_id == 0]
    # eight replies went out, but none names BL-L (0x0A): one carries a wrong motor ID
    assert len(ids) == 8 and 0x0A not in ids
    assert not states[2].fresh
    assert stats.wrong_motor_id + stats.duplicate > before


def test_fault_code_reaches_the_motor_state(rig: Rig) -> None:
    rig.emu.set_fault("fault_code", 1, motor="FR-R")
    states = rig.motors.cycle(HOLD)
    assert states[5].fault == 1 and states[5].fault_name == "over-temperature"
    assert all(s.fault == 0 for i, s in enumerate(states) if i != 5)


def test_fault_imu_dropout(rig: Rig) -> None:
    before = rig.motors.stats.imu_frames
    rig.motors.cycle(HOLD)
    mid = rig.motors.stats.imu_frames
    rig.emu.set_fault("imu_dropout", True)
    for _ in range(3):
        rig.motors.cycle(HOLD)
    assert mid > before  # one sample (4 frames) per lockstep period ...
    assert rig.motors.stats.imu_frames == mid  # ... and none while the IMU is out
    wait_until(
        lambda: not rig.imu.latest().fresh,
        rig.emu.config.imu.stale_after_s + 5.0,
        what="the IMU sample to go stale",
    )


def test_fault_mocap_loss_occlusion_and_nan(rig: Rig) -> None:
    assert rig.emu.natnet is not None
    tap = NatNetTap(rig.emu.natnet.command_port)
    try:
        rig.emu.set_fault("mocap_loss", True)
        for _ in range(5):
            rig.motors.cycle(HOLD)
        assert tap.frames() == []
        rig.emu.set_fault("mocap_loss", False)
        rig.emu.set_fault("mocap_occluded", True)
        for _ in range(3):
            rig.motors.cycle(HOLD)
        occluded = tap.frames()
        assert occluded and not any(f.rigid_bodies[0].tracked for f in occluded)
        rig.emu.set_fault("mocap_occluded", False)
        rig.emu.set_fault("mocap_nan", True)
        for _ in range(3):
            rig.motors.cycle(HOLD)
        nan_frames = tap.frames()
        assert nan_frames and all(math.isnan(f.rigid_bodies[0].x) for f in nan_frames)
    finally:
        tap.close()


def test_fault_reply_latency_makes_replies_late() -> None:
    with make() as emu:
        r = Rig(emu, threaded=True, reply_timeout_s=0.02)
        try:
            r.motors.enable(timeout_s=0.5)
            r.motors.cycle(HOLD)
            emu.flush()  # physics now, so that it cannot hold up the next replies
            emu.set_fault("reply_latency_s", 0.06, motor="FL-R")
            before = r.motors.stats.missing_by_motor["FL-R"]
            states = r.motors.cycle(HOLD)
            assert not states[1].fresh and states[0].fresh
            assert r.motors.stats.missing_by_motor["FL-R"] == before + 1
            emu.flush()
            # Time, not a condition: the host thread sends the held-back reply 60 ms after its command, and it
            # counts as late only when it lands between cycles (the MotorBus cannot tell it from a fresh one
            # during a cycle), which nothing here can see without racing the bus.
            time.sleep(0.1)
            emu.clear_faults()
            late = r.motors.stats.late
            r.motors.cycle(HOLD)
            assert r.motors.stats.late == late + 1  # it did arrive, after its deadline
        finally:
            r.close()


def test_unknown_fault_names_the_knobs(rig: Rig) -> None:
    with pytest.raises(ValueError, match="knobs: drop_replies"):
        rig.emu.set_fault("gremlins", 1)
    with pytest.raises(ValueError, match="motors: FL-L"):
        rig.emu.set_fault("silent", True, motor="XX")


# ------------------------------------------------------------------------------------------- scenarios


def test_control_channel_over_loopback() -> None:
    with make(control_port=0, serve_in_thread=False) as emu:
        assert emu.control_address is not None
        host, port = emu.control_address
        assert host == "127.0.0.1" and port > 0
        r = Rig(emu, threaded=False)
        try:
            r.motors.enable()
            with ControlClient(host, port) as ctl:
                ctl.set_fault("fault_code", 2, motor="FL-L")
                assert r.motors.cycle(HOLD)[0].fault == 2
                ctl.clear_faults()
                ctl.push(220.0, 0.5, "left")
                for _ in range(75):
                    r.motors.cycle(HOLD)
                status = ctl.status()
                assert abs(status["roll"]) > 1.0  # the paper's push topples the standing robot
                ctl.reset()
                status = ctl.status()
                assert abs(status["roll"]) < 0.05 and 0.14 < status["base_pos"][2] < 0.18
                with pytest.raises(ControlError, match="unknown op"):
                    ctl.request(op="levitate")
                with pytest.raises(ControlError, match="force"):
                    ctl.push(-5.0, 0.5)
        finally:
            r.close()


def _trace(seed: int) -> list[tuple[float, ...]]:
    with make(seed=seed, terrain="blocks:10", serve_in_thread=False) as emu:
        r = Rig(emu, threaded=False)
        try:
            r.motors.enable()
            out = []
            for k in range(40):
                q = 1.6 + 0.4 * math.sin(0.4 * k)
                states = r.motors.cycle([MotorCommand.hold(q, 8.6, 0.13)] * 8)
                out.append(tuple(s.q for s in states) + emu.world.base_pose()[0])
            return out
        finally:
            r.close()


def test_lockstep_through_can_repeats_exactly_for_a_seed() -> None:
    assert _trace(5) == _trace(5)


@pytest.mark.parametrize(("period", "trips"), [(0.02, False), (0.05, True)])
def test_firmware_watchdog_runs_on_sim_time_in_lockstep(period: float, trips: bool) -> None:
    """A bus cycle slower than the 25 ms watchdog leaves the motors limp for the rest of each period."""
    # Served from the host thread, to cover the threaded lockstep as well.
    with make(control_period_s=period, natnet=False) as emu:
        r = Rig(emu, threaded=True, reply_timeout_s=0.5)
        try:
            r.motors.enable(timeout_s=0.5)
            for _ in range(3):
                r.motors.cycle(HOLD)
            emu.flush()
            assert (emu.motors[0].counters.watchdog_trips > 0) == trips
        finally:
            r.close()


def test_inproc_transport_serves_the_motor_bus() -> None:
    with make(can=f"inproc:{uuid.uuid4().hex}", serve_in_thread=False, natnet=False) as emu:
        r = Rig(emu, threaded=False)
        try:
            r.motors.enable()
            t0 = flushed_time(emu)
            for _ in range(5):
                states = r.motors.cycle(HOLD)
            assert all(s.fresh for s in states)
            assert flushed_time(emu) == pytest.approx(t0 + 5 * PERIOD)
            assert [s.q for s in states] == pytest.approx([math.pi / 2] * 8, abs=0.1)
        finally:
            r.close()


def test_realtime_clock_runs_physics_without_commands() -> None:
    with make(clock="realtime", natnet=False) as emu:
        tap = open_bus(emu.can_spec)
        try:
            wait_until(lambda: emu.sim_time >= 0.2, 10.0, what="0.2 s of sim time", interval_s=0.02)
            sample_times: list[float] = []
            end = time.monotonic() + 2.0
            while len(sample_times) < 5 and time.monotonic() < end:
                msg = tap.recv(timeout=0.1)
                if msg is not None and msg.arbitration_id == emu.config.imu.sample_time_id:
                    sample_times.append(int.from_bytes(msg.data, "big") * 1e-4)
            assert len(sample_times) == 5
            assert sample_times == sorted(sample_times) and sample_times[-1] > sample_times[0]
        finally:
            tap.shutdown()


def test_realtime_robot_stands_under_the_motor_bus() -> None:
    # A generous watchdog: a shared CI machine may stall this thread for more than the firmware's 25 ms.
    with make(clock="realtime", watchdog_s=0.2, natnet=False) as emu:
        r = Rig(emu, threaded=True, reply_timeout_s=0.05)
        try:
            r.motors.enable(timeout_s=0.5)
            end = time.monotonic() + 1.5
            while time.monotonic() < end:
                states = r.motors.cycle(HOLD)
                time.sleep(0.005)
            assert sum(s.fresh for s in states) >= 7
            assert 0.14 < emu.world.base_pose()[0][2] < 0.18  # standing again after the limp wait
            assert r.imu.latest().t_sample == pytest.approx(emu.sim_time, abs=0.05)
        finally:
            r.close()


def test_socketcand_transport_serves_the_motor_bus() -> None:
    with make(can="socketcand:127.0.0.1:0", natnet=False) as emu:
        assert emu.can_spec.startswith("socketcand:127.0.0.1:")
        bus = open_bus(emu.can_spec)
        try:
            motors = MotorBus(bus, default_motor_configs(), reply_timeout_s=0.5)
            motors.enable(timeout_s=0.5)
            t0 = flushed_time(emu)
            for _ in range(5):
                states = motors.cycle(HOLD)
            assert all(s.fresh for s in states)
            assert flushed_time(emu) == pytest.approx(t0 + 5 * PERIOD)
            motors.disable()
        finally:
            bus.shutdown()


# ------------------------------------------------------------------------- hostile requests (issue 25)


def _ask(address: tuple[str, int], line: bytes) -> dict[str, Any]:
    """One raw request line on a fresh connection, and its answer."""
    with socket.create_connection(address, timeout=10.0) as sock, sock.makefile("rb") as answers:
        sock.sendall(line + b"\n")
        answer: dict[str, Any] = json.loads(answers.readline())
        return answer


def test_control_channel_refuses_non_finite_numbers_naming_the_field() -> None:
    """Issue 25.3: a NaN push direction was accepted and killed the emulator for good."""
    big = b"1" + b"0" * 400  # an integer beyond any float
    cases = [
        (b'{"op": "push", "force_n": NaN, "duration_s": 0.5}', "force_n"),
        (b'{"op": "push", "force_n": 100, "duration_s": Infinity}', "duration_s"),
        (b'{"op": "push", "force_n": 100, "duration_s": 0.5, "direction": [0, NaN, 0]}', "direction[1]"),
        (b'{"op": "push", "force_n": 100, "duration_s": 0.5, "direction": [1e999, 0, 0]}', "direction[0]"),
        (
            b'{"op": "push", "force_n": 100, "duration_s": 0.5, "direction": [-Infinity, 0, 0]}',
            "direction[0]",
        ),
        (b'{"op": "fault", "knob": "drop_rate", "value": NaN}', "value"),
        (b'{"op": "fault", "knob": "drop_replies", "value": ' + big + b"}", "value"),
        (b'{"op": "status", "extra": {"deep": [1, 2, NaN]}}', "extra.deep[2]"),
    ]
    with make(control_port=0, serve_in_thread=False, natnet=False) as emu:
        assert emu.control_address is not None
        for line, field in cases:
            answer = _ask(emu.control_address, line)
            assert answer["ok"] is False, line
            assert answer["error"].startswith(f"ValueError: {field} must be a finite number"), answer
        status = _ask(emu.control_address, b'{"op": "status"}')["result"]
        assert status["physics_error"] is None and status["faults"]["motors"]["FL-L"]["drop_rate"] == 0.0
        assert all(math.isfinite(v) for v in status["base_pos"])


def test_control_channel_refuses_a_deep_request_without_a_traceback(caplog: pytest.LogCaptureFixture) -> None:
    """Issue 25.11c: a 30,000-deep JSON array printed a RecursionError traceback."""
    with make(control_port=0, serve_in_thread=False, natnet=False) as emu:
        assert emu.control_address is not None
        for depth in (30_000, 500):  # deeper than json's recursion limit, and within it but absurd
            line = b'{"op": "status", "x": ' + b"[" * depth + b"]" * depth + b"}"
            answer = _ask(emu.control_address, line)
            assert answer["ok"] is False and "at most 8 deep" in answer["error"], answer["error"][:200]
        assert _ask(emu.control_address, b'{"op": "status"}')["ok"]
    assert not [r for r in caplog.records if r.exc_info], "a traceback was logged"


def test_control_channel_caps_its_connections() -> None:
    """Issue 25.11c: 300 idle connections held 300 threads. The one over the cap is told why and closed."""
    with make(control_port=0, serve_in_thread=False, natnet=False) as emu:
        assert emu.control_address is not None
        held = [socket.create_connection(emu.control_address, timeout=10.0) for _ in range(MAX_CONNECTIONS)]
        try:
            for sock in held:  # each one served: its thread is running
                sock.sendall(b'{"op": "status"}\n')
                assert json.loads(sock.makefile("rb").readline())["ok"]
            with socket.create_connection(emu.control_address, timeout=10.0) as extra:
                refusal = extra.makefile("rb").readline()
                assert "too many control connections" in json.loads(refusal)["error"]
                assert extra.recv(1) == b""  # and closed
            assert emu._control.connections == MAX_CONNECTIONS
            served = [t for t in threading.enumerate() if t.name == "emulator-control-conn"]
            assert len(served) <= MAX_CONNECTIONS
            held.pop().close()  # a freed place is taken by the next one
            wait_until(lambda: emu._control.connections < MAX_CONNECTIONS, 10.0, what="the freed place")
            with ControlClient(*emu.control_address) as ctl:
                assert ctl.status()["physics_error"] is None
        finally:
            for sock in held:
                sock.close()


def test_control_channel_closes_idle_connections() -> None:
    with make(natnet=False, serve_in_thread=False) as emu:
        server = ControlServer(emu, idle_timeout_s=0.3).start()
        try:
            idle = socket.create_connection(server.address, timeout=10.0)
            busy = ControlClient(*server.address)
            wait_until(lambda: server.connections == 2, 10.0, what="both connections served")
            goodbye = idle.makefile("rb").readline()  # the server speaks first, after the idle time
            assert "idle" in json.loads(goodbye)["error"] and idle.recv(1) == b""
            assert server.idle_closed >= 1
            idle.close()
            busy.close()
            wait_until(lambda: server.connections == 0, 10.0, what="the connections to end")
        finally:
            server.close()


# ------------------------------------------------------------------------- a physics blow-up (issue 25.3)


@pytest.mark.parametrize("clock", ["realtime", "lockstep"])
def test_a_non_finite_physics_state_stops_the_robot_and_reset_recovers_it(
    clock: str, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """The physics thread died of int(NaN) in the motor model, the CAN thread of int(NaN) in pack_reply, and
    no motor answered again, not even after a reset, while status still answered as if healthy. A NaN state
    (here a NaN force applied straight to the pybullet world) now stops the robot like a power failure:
    status and log say so, no motor answers, no thread dies, and reset brings all 8 back."""
    died: list[threading.ExceptHookArgs] = []
    monkeypatch.setattr(threading, "excepthook", died.append)
    # realtime: its own physics thread; lockstep: physics on the CAN host's thread
    with make(clock=clock, control_port=0, watchdog_s=0.2, natnet=False) as emu:
        assert emu.control_address is not None
        r = Rig(emu, threaded=True, reply_timeout_s=0.05)
        try:
            r.motors.enable(timeout_s=0.5)
            assert sum(s.fresh for s in r.motors.cycle(HOLD)) == 8
            emu.world.push((math.nan, 0.0, 0.0), 1.0)
            with ControlClient(*emu.control_address) as ctl:
                status = wait_until(
                    lambda: ctl.status() if ctl.status()["physics_error"] else None,
                    20.0,
                    what="status to report the blow-up",
                    tick=lambda: r.motors.cycle(HOLD),
                )
                assert "non-finite" in status["physics_error"] and status["base_pos"] is None
                assert "the physics stopped: non-finite" in caplog.text
                assert sum(s.fresh for s in r.motors.cycle(HOLD)) == 0  # no motor answers
                assert emu.motors[0].counters.unpowered > 0
                ctl.reset()  # the emulator's power cycle
                assert ctl.status()["physics_error"] is None
                wait_until(
                    lambda: sum(s.fresh for s in r.motors.cycle([MotorCommand.limp()] * 8)) == 8,
                    10.0,
                    what="8 of 8 motors to answer again",
                )
                r.motors.enable(timeout_s=0.5)  # back in rest mode after the power cycle, and enabled again
                t0 = emu.sim_time
                wait_until(
                    lambda: emu.sim_time > t0 + 0.1,
                    20.0,
                    what="physics to run again",
                    tick=lambda: r.motors.cycle(HOLD),
                )
                status = ctl.status()
                assert status["physics_error"] is None
                assert all(math.isfinite(v) for v in status["base_pos"])
        finally:
            r.close()
    assert died == [], [f"{d.thread.name if d.thread else '?'}: {d.exc_value!r}" for d in died]
