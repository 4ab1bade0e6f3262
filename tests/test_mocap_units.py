"""Smaller pieces of the mocap package: frame sizes, model definitions, connect forms, axes, echo clock,
URLs, the Vicon codec and reader, and the MocapSource queue."""

from __future__ import annotations

import dataclasses
import json
import math
import time

import numpy as np
import pytest

from minitaur_hil.mocap.axes import position_yup_to_zup, position_zup_to_yup, quat_yup_to_zup, quat_zup_to_yup
from minitaur_hil.mocap.clock import EchoClockOffset
from minitaur_hil.mocap.natnet_client import NatNetClient
from minitaur_hil.mocap.natnet_frame import (
    FrameLayout,
    FrameOfData,
    RigidBodyData,
    decode_frame,
    encode_frame,
)
from minitaur_hil.mocap.natnet_messages import (
    ConnectRequest,
    MarkerSetDescription,
    ModelDefinitions,
    OtherDescription,
    RigidBodyDescription,
    decode_modeldef,
    encode_modeldef,
    split_packet,
)
from minitaur_hil.mocap.sample import MocapSample
from minitaur_hil.mocap.source import MocapSource
from minitaur_hil.mocap.urls import SourceURLError, open_source
from minitaur_hil.mocap.vicon import (
    ViconObject,
    ViconSender,
    ViconSource,
    decode_vicon,
    encode_vicon,
    euler_xyz_to_quat,
)

# float32-exact values, so decode(encode(frame)) == frame
ONE_BODY = FrameOfData(7, (RigidBodyData(1, 0.5, 0.25, 0.125, 0.0, 0.0, 0.0, 1.0, 0.0, 1),), 1.5, 10, 20, 30)


def test_minimal_frames_have_the_reference_sizes() -> None:
    assert len(encode_frame(ONE_BODY, FrameLayout.V3)) == 120
    with_stamp = dataclasses.replace(ONE_BODY, precision_timestamp=(5, 6))
    v41 = encode_frame(with_stamp, FrameLayout.V41)
    assert len(v41) == 164
    assert decode_frame(split_packet(v41)[1], FrameLayout.V41) == with_stamp
    assert len(encode_frame(ONE_BODY, FrameLayout.V41)) == 156  # a 4.1 server that omits the stamp


def test_41_model_definitions_carry_sizes_and_skip_unknown_types() -> None:
    defs = ModelDefinitions(
        (
            MarkerSetDescription("robot", ("a", "b")),
            RigidBodyDescription("robot", 3, -1, (0.0, 0.1, 0.0), ((0.1, 0.0, 0.0),), (7,), ("m1",)),
            OtherDescription(5, b"\x01\x02\x03"),
        )
    )
    for version in ((4, 1), (4, 2)):
        datagram = encode_modeldef(defs, version)
        decoded = decode_modeldef(split_packet(datagram)[1], version)
        assert decoded.rigid_body_names() == {3: "robot"}
        assert decoded.descriptions[2] == OtherDescription(5, b"\x01\x02\x03")
        rb = decoded.descriptions[1]
        assert isinstance(rb, RigidBodyDescription)
        assert rb.quat_offset == ((0.0, 0.0, 0.0, 1.0) if version == (4, 2) else None)
        assert encode_modeldef(decoded, version) == datagram


def test_pre_41_unknown_description_types_end_the_walk_keeping_names() -> None:
    defs = ModelDefinitions((RigidBodyDescription("robot", 3),))
    payload = split_packet(encode_modeldef(defs, (3, 0)))[1]
    payload = (2).to_bytes(4, "little") + payload[4:] + (5).to_bytes(4, "little") + b"junk"
    decoded = decode_modeldef(payload, (3, 0))
    assert decoded.incomplete and decoded.rigid_body_names() == {3: "robot"}


def test_connect_request_sdk4_form_carries_the_requested_bitstream() -> None:
    datagram = ConnectRequest(name="minitaur-hil", requested_bitstream=(4, 1, 0, 0)).encode()
    message_id, payload = split_packet(datagram)
    assert (message_id, len(payload)) == (0, 273)
    assert ConnectRequest.decode(payload).requested_bitstream == (4, 1, 0, 0)
    assert ConnectRequest.decode(b"Ping\0").name == "Ping"  # the SDK Python form is tolerated


def _rot(q: tuple[float, float, float, float]) -> np.ndarray:
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


C = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # +90 deg about X: Y-up -> Z-up


def test_y_up_to_z_up_is_a_change_of_basis_for_positions_and_orientations() -> None:
    assert position_yup_to_zup(0.0, 1.0, 0.0) == (0.0, -0.0, 1.0)  # Motive's up is the robot's up
    rng = np.random.default_rng(3)
    for _ in range(20):
        p = tuple(rng.normal(size=3))
        raw = rng.normal(size=4)
        qx, qy, qz, qw = (float(c) for c in raw / np.linalg.norm(raw))
        q = (qx, qy, qz, qw)
        assert np.allclose(position_yup_to_zup(*p), C @ np.array(p))
        assert np.allclose(_rot(quat_yup_to_zup(*q)), C @ _rot(q) @ C.T)
        assert np.allclose(position_zup_to_yup(*position_yup_to_zup(*p)), p)
        assert np.allclose(quat_zup_to_yup(*quat_yup_to_zup(*q)), q)


def test_echo_clock_keeps_the_minimum_rtt_offset() -> None:
    clock = EchoClockOffset(window=8)
    assert clock.offset is None and clock.to_local(5.0) is None
    f = 1_000_000
    # server = local + 100 s; a 2 ms round trip with the stamp 1.5 ms in (error 0.5 ms), then a clean 0.2 ms one
    assert clock.add(1.000, 1.002, int((1.0015 + 100.0) * f), f)
    assert clock.offset == pytest.approx(100.0005, abs=1e-6)
    assert clock.add(2.000, 2.0002, int((2.0001 + 100.0) * f), f)
    assert clock.offset == pytest.approx(100.0, abs=2e-6) and clock.rtt == pytest.approx(0.0002)
    assert clock.to_local(150.0) == pytest.approx(50.0, abs=2e-6)
    assert not clock.add(3.0, 2.9, 0, f) and not clock.add(3.0, 3.1, 0, 0) and not clock.add(3.0, 4.0, 0, f)
    assert clock.count == 2


def test_urls_open_the_right_sources_with_defaults() -> None:
    unicast = open_source("natnet://10.1.2.3")
    assert isinstance(unicast, NatNetClient)
    assert (unicast.server, unicast.command_port, unicast.multicast_group) == ("10.1.2.3", 1510, None)
    multicast = open_source("natnet+multicast://239.255.42.99?server=10.1.2.3&interface=10.1.2.4&version=3.1")
    assert isinstance(multicast, NatNetClient)
    assert (multicast.multicast_group, multicast.data_port, multicast.interface) == (
        "239.255.42.99",
        1511,
        "10.1.2.4",
    )
    assert multicast.protocol.configured_version == (3, 1)
    vicon = open_source("vicon://")
    assert isinstance(vicon, ViconSource) and (vicon.bind_ip, vicon.port) == ("127.0.0.1", 51001)
    vicon2 = open_source("vicon://127.0.0.1:6000?sender=10.0.0.9")
    assert isinstance(vicon2, ViconSource) and (vicon2.port, vicon2.sender) == (6000, "10.0.0.9")


@pytest.mark.parametrize(
    "url",
    [
        "qualisys://x",
        "natnet://",
        "natnet://h:70000",
        "natnet://h?bogus=1",
        "natnet://h?version=2.9",
        "natnet://h?up=x",
        "natnet+multicast://10.0.0.1",
    ],
)
def test_bad_urls_are_rejected_with_a_reason(url: str) -> None:
    with pytest.raises(SourceURLError):
        open_source(url)


def test_euler_xyz_matches_the_product_of_axis_rotations() -> None:
    def axis(i: int, a: float) -> np.ndarray:
        c, s = math.cos(a), math.sin(a)
        j, k = (i + 1) % 3, (i + 2) % 3
        m = np.eye(3)
        m[j, j], m[j, k], m[k, j], m[k, k] = c, -s, s, c
        return m

    rx, ry, rz = 0.3, -0.7, 2.1
    q = euler_xyz_to_quat(rx, ry, rz)
    assert np.allclose(_rot(q), axis(0, rx) @ axis(1, ry) @ axis(2, rz))


def test_vicon_codec_bounds_and_item_skipping() -> None:
    datagram = encode_vicon(5, [ViconObject("a", (1.0, 2.0, 3.0), (0.0, 0.0, 0.0))], buffer_size=256)
    assert len(datagram) == 256
    other_item = b"\x07" + (80).to_bytes(2, "little") + b"z" * 80  # another kind, another size: skipped
    mixed = datagram[:4] + b"\x02" + other_item + datagram[5:]
    frame, objects = decode_vicon(mixed)
    assert frame == 5 and [o.name for o in objects] == ["a"]
    source = ViconSource("127.0.0.1", 0)
    for bad in (
        b"\x01\x00",
        datagram[:4] + b"\x09" + datagram[5:100],
        datagram[:5] + b"\x00\x10\x00" + datagram[8:],
    ):
        source.handle_datagram(bad, "127.0.0.1", 1.0)
    assert source.drops == {"short_datagram": 1, "absurd_count": 1, "byte_count_mismatch": 1}


def test_vicon_reader_over_loopback_converts_and_filters() -> None:
    with ViconSource("127.0.0.1", 0, sender="127.0.0.1") as source:
        sender = ViconSender(source.address)
        try:
            sender.send(1, [ViconObject("quad", (1000.0, -500.0, 250.0), (0.0, 0.0, math.pi / 2))])
            sender.send(2, [ViconObject("quad", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))])  # occluded: all zero
            deadline = time.monotonic() + 5.0
            samples: list[MocapSample] = []
            while len(samples) < 2 and time.monotonic() < deadline:
                source.wait_for_sample(0.5)
                samples += source.drain()
        finally:
            sender.close()
    first, second = samples
    assert first.pos == pytest.approx((1.0, -0.5, 0.25)) and first.tracked
    assert first.quat == pytest.approx((0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)))
    assert not second.tracked and second.flags == ("untracked",)
    assert source.latest("quad") == second and source.latest(first.body_id) == second
    foreign = ViconSource("127.0.0.1", 0, sender="10.0.0.1")
    foreign.handle_datagram(encode_vicon(1, []), "127.0.0.1", 0.0)
    assert foreign.drops == {"foreign_source": 1}


class _ListSource(MocapSource):
    def _start(self) -> None:
        pass

    def _close(self) -> None:
        pass

    def push(self, n: int) -> None:
        self._publish(
            MocapSample(
                i, i % 2, f"b{i % 2}", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), True, 0.0, 0.0, 0.0, 0.0, None
            )
            for i in range(n)
        )


def test_source_queue_is_bounded_and_counts_overflow() -> None:
    source = _ListSource(queue_size=3)
    assert not source.wait_for_sample(0.01)
    with source:
        source.push(5)
        assert source.wait_for_sample(0.01)
        assert [s.frame for s in source.drain()] == [2, 3, 4]
        assert source.drops == {"queue_overflow": 2}
        latest = source.latest("b1")
        assert latest is not None and latest.frame == 3 and source.latest(0) == source.latest("b0")
        assert source.counters["samples"] == 5
    source.close()  # idempotent
    assert source.closed
    with pytest.raises(RuntimeError):
        source.start()


def test_echo_json_of_an_invalid_pose_is_strict_json() -> None:
    nan = math.nan
    sample = MocapSample(
        1, 2, "", (nan, 0.0, 0.0), (0.0, 0.0, 0.0, nan), False, nan, None, 1.0, 1.0, None, False
    )
    line = json.dumps(sample.to_json_dict(), allow_nan=False)
    assert json.loads(line)["pos"] == [None, 0.0, 0.0] and json.loads(line)["latency"] is None
