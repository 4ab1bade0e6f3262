"""NatNetServer and NatNetClient talking over loopback UDP (ephemeral ports, 127.0.0.1 only).

Covers the handshake (connect, server info, model definitions, echo, keep-alive, disconnect), both frame
profiles, unicast and multicast, the Z-up <-> Y-up round trip, and the server's fault knobs as the client
sees them.
"""

from __future__ import annotations

import math
import socket
import struct
from collections.abc import Iterator

import pytest

from minitaur_hil.mocap.natnet_client import NatNetClient
from minitaur_hil.mocap.natnet_messages import MessageId, packet, split_packet
from minitaur_hil.mocap.natnet_server import NatNetServer, RigidBodyPose
from minitaur_hil.mocap.sample import MocapSample
from minitaur_hil.mocap.urls import open_source
from tests.helpers import wait_until

WAIT_S = 5.0  # generous: the CI machine is shared; nothing here asserts on timing


def _connect(server: NatNetServer, **kw: object) -> NatNetClient:
    client = NatNetClient("127.0.0.1", server.command_port, **kw)  # type: ignore[arg-type]
    client.start()
    assert client.wait_connected(WAIT_S)
    wait_until(lambda: len(server.clients) == 1)
    return client


def _exchange(
    server: NatNetServer, client: NatNetClient, bodies: list[RigidBodyPose], n: int = 1
) -> list[MocapSample]:
    """Send n frames, each after the previous one arrived; return all samples."""
    out: list[MocapSample] = []
    for _ in range(n):
        server.send_frame(bodies)
        assert client.wait_for_sample(WAIT_S)
        out += client.drain()
    return out


@pytest.fixture(params=["4.1", "3.1"])
def pair(request: pytest.FixtureRequest) -> Iterator[tuple[NatNetServer, NatNetClient]]:
    server = NatNetServer(profile=request.param, seed=1)
    server.start()
    client = _connect(server)
    yield server, client
    client.close()
    server.close()


BASE = RigidBodyPose(1, "base", (0.5, -0.25, 0.3), (0.1, 0.2, 0.3, math.sqrt(1 - 0.14)))


def test_unicast_frames_arrive_in_the_z_up_frame_they_were_sent_in(
    pair: tuple[NatNetServer, NatNetClient],
) -> None:
    server, client = pair
    (sample,) = _exchange(server, client, [BASE])
    assert sample.pos == pytest.approx(BASE.pos, abs=1e-6)
    assert sample.quat == pytest.approx(BASE.quat, abs=1e-6)
    assert sample.tracked and sample.valid and sample.frame == server.frame_number
    assert sample.t_mocap == pytest.approx(server.frame_number / server.rate_hz)
    assert client.drops == {}
    info = client.server_info
    assert info is not None and info.natnet_version[:2] == ((4, 1) if server.profile == "4.1" else (3, 1))


def test_names_come_from_model_definitions_and_follow_changes(
    pair: tuple[NatNetServer, NatNetClient],
) -> None:
    server, client = pair
    _exchange(server, client, [BASE])
    wait_until(lambda: client.names == {1: "base"})
    box = RigidBodyPose(9, "box", (1.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
    server.send_frame([BASE, box])  # the server flags "models changed"; the client asks again

    def named() -> bool:
        server.send_frame([BASE, box])
        return client.names == {1: "base", 9: "box"}

    wait_until(named)

    def box_sample() -> bool:
        # A frame decoded before the new names arrived carries no name: keep frames coming until one does.
        server.send_frame([BASE, box])
        s = client.latest("box")
        return s is not None and s.body_id == 9

    wait_until(box_sample)
    latest = client.latest(9)
    assert latest is not None and latest.name == "box"


def test_echo_gives_a_clock_offset_and_latency_from_the_stamps(
    pair: tuple[NatNetServer, NatNetClient],
) -> None:
    server, client = pair
    wait_until(lambda: client.clock_offset is not None)
    (sample,) = _exchange(server, client, [BASE])
    # server ticks count from its start; the offset maps them onto the client's monotonic clock
    assert client.clock_offset is not None
    # how close to the 4 ms knob depends on the echo round trips of a loaded machine: exactness is a unit test
    assert sample.latency is not None
    assert sample.t_local == pytest.approx(sample.t_receive - sample.latency)


def test_occlusion_repeats_the_last_pose_with_tracking_cleared(
    pair: tuple[NatNetServer, NatNetClient],
) -> None:
    server, client = pair
    _exchange(server, client, [BASE])
    server.faults.occluded.add(1)
    moved = RigidBodyPose(1, "base", (2.0, 2.0, 0.3), BASE.quat)
    (sample,) = _exchange(server, client, [moved])
    assert not sample.tracked and sample.flags == ("untracked",)
    assert sample.pos == pytest.approx(BASE.pos, abs=1e-6)
    server.faults.occluded.clear()
    (back,) = _exchange(server, client, [moved])
    assert back.tracked and back.pos == pytest.approx(moved.pos, abs=1e-6)


def test_nan_injection_yields_invalid_samples(pair: tuple[NatNetServer, NatNetClient]) -> None:
    server, client = pair
    server.faults.nan_bodies.add(1)
    (sample,) = _exchange(server, client, [BASE])
    assert not sample.valid and not sample.tracked and "invalid_pose" in sample.flags


def test_dropped_frames_show_up_as_gaps(pair: tuple[NatNetServer, NatNetClient]) -> None:
    server, client = pair
    _exchange(server, client, [BASE])
    server.faults.drop_rate = 1.0
    for _ in range(3):
        server.send_frame([BASE])
    server.faults.drop_rate = 0.0
    (sample,) = _exchange(server, client, [BASE])
    assert sample.frame == server.frame_number
    assert client.counters["frame_gaps"] == 1 and client.counters["frames_missed"] == 3


def test_version_mismatch_is_detected_and_counted(pair: tuple[NatNetServer, NatNetClient]) -> None:
    server, client = pair
    server.faults.version_mismatch = True
    (sample,) = _exchange(server, client, [BASE])
    assert sample.pos == pytest.approx(BASE.pos, abs=1e-6)
    assert client.counters["version_mismatch"] == 1


def test_a_refused_server_version_drops_frames() -> None:
    with NatNetServer() as server:
        server.faults.announce_version = (0, 0, 0, 0)
        with NatNetClient("127.0.0.1", server.command_port, connect_retry_s=0.05) as client:
            wait_until(lambda: client.drops.get("unsupported_version", 0) >= 1)
            assert client.server_info is None
            wait_until(lambda: len(server.clients) == 1)  # keep-alive registers it all the same
            server.send_frame([BASE])
            wait_until(lambda: client.drops.get("no_server_info", 0) == 1)
            assert client.drain() == []


def test_keepalive_registers_and_disconnect_removes_the_client() -> None:
    with NatNetServer(client_timeout_s=30.0) as server:
        client = _connect(server, keepalive_s=0.05)
        served = server.requests_served
        wait_until(lambda: server.requests_served >= served + 3)  # keep-alives keep coming
        client.close()
        wait_until(lambda: server.clients == [])


def test_streaming_thread_sends_at_its_rate_from_the_provider() -> None:
    calls = []

    def provider() -> list[RigidBodyPose]:
        calls.append(1)
        return [RigidBodyPose(2, "robot", (len(calls) * 0.001, 0.0, 0.2), (0.0, 0.0, 0.0, 1.0))]

    with NatNetServer(pose_provider=provider, rate_hz=200.0) as server, open_source(server.url) as source:
        wait_until(lambda: len(source.drain()) > 0 and source.latest("robot") is not None)
        wait_until(lambda: source.counters.get("frames", 0) >= 20)
        frames = [s.frame for s in source.drain()]
        assert frames == sorted(frames)


def test_multicast_on_loopback() -> None:
    group = "239.255.42.98"
    try:
        server = NatNetServer(multicast_group=group)
        server.start()
    except OSError as exc:
        pytest.skip(f"no multicast on loopback here: {exc}")
    try:
        assert server.url.startswith(f"natnet+multicast://{group}:{server.data_port}?server=127.0.0.1")
        source = open_source(server.url)
        assert isinstance(source, NatNetClient)
        try:
            source.start()
        except OSError as exc:
            pytest.skip(f"cannot join {group} on loopback: {exc}")
        with source:
            assert source.wait_connected(WAIT_S)
            assert server.clients == []  # multicast: nobody to register
            wait_until(lambda: (server.send_frame([BASE]), source.latest(1))[1] is not None)
            sample = source.latest(1)
            assert sample is not None and sample.pos == pytest.approx(BASE.pos, abs=1e-6)
            assert source.drops == {}
    finally:
        server.close()


def _ask(server: NatNetServer, datagram: bytes) -> tuple[int, bytes]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(WAIT_S)
    try:
        sock.sendto(datagram, ("127.0.0.1", server.command_port))
        reply, _ = sock.recvfrom(65536)
    finally:
        sock.close()
    return split_packet(reply)


def test_server_answers_requests_and_tolerates_trailing_bytes() -> None:
    with NatNetServer(rate_hz=240.0) as server:
        assert _ask(server, packet(MessageId.CONNECT))[0] == MessageId.SERVER_INFO  # nDataBytes 0
        assert _ask(server, packet(MessageId.CONNECT, b"Ping\0"))[0] == MessageId.SERVER_INFO
        assert _ask(server, packet(MessageId.DISCOVERY, b"\0" * 264))[0] == MessageId.SERVER_INFO
        assert _ask(server, packet(MessageId.REQUEST_MODELDEF, b"\0"))[0] == MessageId.MODELDEF
        rid, payload = _ask(server, packet(MessageId.REQUEST, b"FrameRate\0"))
        assert rid == MessageId.RESPONSE and struct.unpack("<f", payload)[0] == 240.0
        rid, payload = _ask(server, packet(MessageId.REQUEST, b"Bitstream\0"))
        assert (rid, payload) == (MessageId.RESPONSE, b"Bitstream,4.1\0")
        rid, payload = _ask(server, packet(MessageId.REQUEST, b"Bitstream,3.1\0"))
        assert payload == b"Bitstream,3.1\0" and server.profile == "3.1"
        assert _ask(server, packet(MessageId.REQUEST, b"TestRequest\0"))[0] == MessageId.UNRECOGNIZED_REQUEST
        rid, payload = _ask(server, packet(MessageId.ECHO_REQUEST, struct.pack("<Q", 42)))
        assert rid == MessageId.ECHO_RESPONSE and struct.unpack("<QQ", payload)[0] == 42


def test_name_garbage_knob_is_read_up_to_the_nul() -> None:
    with NatNetServer(server_name="Motive") as server:
        server.faults.name_garbage = True
        client = _connect(server)
        with client:
            info = client.server_info
            assert info is not None and info.name == "Motive"
            assert info.raw_name_field is not None and info.raw_name_field[7:] != b"\0" * 249


def test_duplicated_frames_are_dropped_by_the_client(pair: tuple[NatNetServer, NatNetClient]) -> None:
    server, client = pair
    server.faults.duplicate_rate = 1.0
    samples = _exchange(server, client, [BASE], n=3)
    server.send_frame([BASE])  # the last frame's copy must have been handled before this one arrives
    assert client.wait_for_sample(WAIT_S)
    samples += client.drain()
    assert [s.frame for s in samples] == list(range(samples[0].frame, samples[0].frame + 4))
    wait_until(lambda: client.drops.get("duplicate_frame", 0) == 4)


def test_frames_can_go_to_a_fixed_client_data_port() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    with NatNetServer(unicast_data_port=port) as server:
        client = _connect(server, data_port=port)
        with client:
            (sample,) = _exchange(server, client, [BASE])
            assert sample.pos == pytest.approx(BASE.pos, abs=1e-6) and client.drops == {}
