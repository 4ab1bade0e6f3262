"""The NatNet codec against real Motive 2.1 / NatNet 3.0 captures (tests/fixtures/natnet).

Every captured message re-encodes byte for byte; all 518 frames of traffic.pcapng decode through the
reader's receive path; the 251 frames the official SDK sample client printed match its values.
"""

from __future__ import annotations

import hashlib
import re
import socket
import statistics
from dataclasses import dataclass, field
from pathlib import Path

import dpkt
import pytest

from minitaur_hil.mocap.drops import DropReason
from minitaur_hil.mocap.natnet_frame import SECTIONS, FrameLayout, FrameOfData, decode_frame, encode_frame
from minitaur_hil.mocap.natnet_messages import (
    ConnectRequest,
    MarkerSetDescription,
    MessageId,
    RigidBodyDescription,
    ServerInfo,
    decode_echo_request,
    decode_echo_response,
    decode_modeldef,
    encode_echo_request,
    encode_echo_response,
    encode_modeldef,
    packet,
    split_packet,
)
from minitaur_hil.mocap.natnet_protocol import NatNetProtocol, software_latency, system_latency
from minitaur_hil.mocap.sample import MocapSample

SERVER_IP = "192.168.0.106"
CLIENT_IP = "192.168.0.100"
CAPTURE_FREQUENCY = 3_312_787


@pytest.fixture(scope="module")
def natnet_dir(fixtures_dir: Path) -> Path:
    return fixtures_dir / "natnet"


def _reencode(datagram: bytes) -> bytes:
    """Decode one captured datagram with the codec for its message id and encode the result again."""
    message_id, payload = split_packet(datagram)
    if message_id == MessageId.FRAMEOFDATA:
        return encode_frame(decode_frame(payload, FrameLayout.V3, detail=True), FrameLayout.V3)
    if message_id == MessageId.SERVER_INFO:
        return ServerInfo.decode(payload).encode()
    if message_id in (MessageId.CONNECT, MessageId.DISCOVERY):
        return ConnectRequest.decode(payload).encode(message_id)
    if message_id == MessageId.MODELDEF:
        return encode_modeldef(decode_modeldef(payload, (3, 0)), (3, 0))
    if message_id == MessageId.ECHO_REQUEST:
        return encode_echo_request(decode_echo_request(payload))
    if message_id == MessageId.ECHO_RESPONSE:
        return encode_echo_response(*decode_echo_response(payload))
    if message_id == MessageId.REQUEST_MODELDEF:
        return packet(message_id, payload)
    raise AssertionError(f"no codec for message id {message_id}")


BIN_FILES = [
    "connect_packet_v3.bin",
    "discovery_packet_v3.bin",
    "echorequest_packet_v3.bin",
    "echoresponse_packet_v3.bin",
    "mocapframe_packet_occluded_v3.bin",
    "mocapframe_packet_v3.bin",
    "modeldef_packet_v3.bin",
    "requestmodeldef_packet_v3.bin",
    "serverinfo_packet_v3.bin",
]


@pytest.mark.parametrize("name", BIN_FILES)
def test_every_captured_message_reencodes_byte_for_byte(natnet_dir: Path, name: str) -> None:
    datagram = (natnet_dir / name).read_bytes()
    assert _reencode(datagram) == datagram


def test_the_fixture_set_is_the_one_documented(natnet_dir: Path) -> None:
    assert sorted(p.name for p in natnet_dir.glob("*.bin")) == BIN_FILES
    digest = hashlib.sha256((natnet_dir / "mocapframe_packet_v3.bin").read_bytes()).hexdigest()
    assert digest == "b0fdf27bf39ee515d97b8d28040293196f9b506fe04d868bd62bd9768ddcee3f"


def test_mocap_frame_decodes_to_the_reference_values(natnet_dir: Path) -> None:
    message_id, payload = split_packet((natnet_dir / "mocapframe_packet_v3.bin").read_bytes())
    assert (message_id, len(payload)) == (7, 332)
    frame = decode_frame(payload, FrameLayout.V3, detail=True)
    assert frame.frame_number == 162734
    assert frame.marker_sets == ()
    assert len(frame.other_markers) == 5
    assert frame.other_markers[0] == pytest.approx((0.127216, 1.505028, -0.885828), abs=1e-6)
    (rb,) = frame.rigid_bodies
    assert rb.id == 2 and rb.params == 1 and rb.tracked
    assert (rb.x, rb.y, rb.z) == pytest.approx((0.174447, 1.447131, -0.734304), abs=1e-6)
    assert (rb.qx, rb.qy, rb.qz, rb.qw) == pytest.approx((-0.054594, 0.509948, 0.043704, -0.857358), abs=1e-6)
    assert rb.mean_error == pytest.approx(5.152e-4, rel=1e-3)
    ids = [(m.id >> 16, m.id & 0xFFFF, m.params) for m in frame.labeled_markers]
    assert ids == [(2, 1, 10), (2, 2, 10), (2, 3, 10), (2, 4, 10), (2, 5, 10), (0, 50007, 18)]
    assert frame.labeled_markers[5].size == pytest.approx(0.020157, abs=1e-6)
    assert frame.labeled_markers[0].residual == pytest.approx(2.07e-4, rel=1e-2)
    assert frame.timestamp == pytest.approx(162734 / 120)
    assert (frame.stamp_mid_exposure, frame.stamp_data_received, frame.stamp_transmit) == (
        1416497730518,
        1416497745808,
        1416497748722,
    )
    assert (frame.params, frame.end_tag, frame.precision_timestamp) == (0, 0, None)
    assert software_latency(frame, CAPTURE_FREQUENCY) == pytest.approx(0.880e-3, abs=1e-6)
    assert system_latency(frame, CAPTURE_FREQUENCY) == pytest.approx(5.495e-3, abs=1e-6)


def test_occluded_marker_frame_decodes_and_keeps_the_body_tracked(natnet_dir: Path) -> None:
    _, payload = split_packet((natnet_dir / "mocapframe_packet_occluded_v3.bin").read_bytes())
    frame = decode_frame(payload, FrameLayout.V3, detail=True)
    assert frame.frame_number == 269007
    assert [(s.name, len(s.markers)) for s in frame.marker_sets] == [("FakeTree", 5), ("all", 5)]
    assert frame.marker_sets[0].markers == frame.marker_sets[1].markers
    (rb,) = frame.rigid_bodies
    assert rb.id == 7 and rb.tracked
    assert (rb.x, rb.y, rb.z) == pytest.approx((-0.154132, 0.282945, 0.470664), abs=1e-6)
    assert [(m.id >> 16, m.id & 0xFFFF, m.params & 1) for m in frame.labeled_markers] == [
        (7, 2, 1),
        (7, 3, 0),
        (7, 4, 0),
        (7, 5, 0),
    ]
    assert frame.timestamp == pytest.approx(8966.9)


def test_server_info_name_stops_at_the_nul_despite_garbage(natnet_dir: Path) -> None:
    _, payload = split_packet((natnet_dir / "serverinfo_packet_v3.bin").read_bytes())
    info = ServerInfo.decode(payload)
    assert info.name == "Motive"
    assert info.raw_name_field is not None and info.raw_name_field[7:9] == b"ib"
    assert (info.app_version, info.natnet_version) == ((2, 1, 0, 0), (3, 0, 0, 0))
    assert (info.clock_frequency, info.data_port, info.multicast, info.multicast_group) == (
        CAPTURE_FREQUENCY,
        1511,
        True,
        "239.255.42.99",
    )


def test_model_definitions_name_the_rigid_body(natnet_dir: Path) -> None:
    _, payload = split_packet((natnet_dir / "modeldef_packet_v3.bin").read_bytes())
    defs = decode_modeldef(payload, (3, 0))
    rb, quad, everything = defs.descriptions
    assert isinstance(rb, RigidBodyDescription)
    assert (rb.name, rb.id, rb.parent_id, rb.offset) == ("RaceQuad", 2, -1, (0.0, 0.0, 0.0))
    assert rb.marker_positions[0] == pytest.approx((0.1612, 0.0351, -0.0322), abs=1e-4)
    assert rb.marker_labels == (0,) * 5 and rb.marker_names is None
    assert quad == MarkerSetDescription("RaceQuad", tuple(f"Marker{i}" for i in range(1, 6)))
    assert everything == MarkerSetDescription("all", tuple(f"RaceQuad_{i}" for i in range(1, 6)))
    assert defs.rigid_body_names() == {2: "RaceQuad"}


# -- the whole capture ---------------------------------------------------------------------------------------


@dataclass
class Capture:
    datagrams: list[tuple[float, str, bytes]]  # (capture time, source ip, UDP payload)


@pytest.fixture(scope="module")
def capture(natnet_dir: Path) -> Capture:
    out = []
    with (natnet_dir / "traffic.pcapng").open("rb") as fh:
        for ts, raw in dpkt.pcapng.Reader(fh):
            ip = dpkt.ethernet.Ethernet(raw).data
            if isinstance(ip, dpkt.ip.IP) and isinstance(ip.data, dpkt.udp.UDP):
                out.append((float(ts), socket.inet_ntoa(ip.src), bytes(ip.data.data)))
    return Capture(out)


@dataclass
class Replay:
    samples: list[MocapSample] = field(default_factory=list)
    frames: list[FrameOfData] = field(default_factory=list)
    drops: dict[str, int] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    protocol: NatNetProtocol | None = None


def _replay(capture: Capture) -> Replay:
    """Feed the capture through the reader's receive path, as the client machine saw it."""
    replay = Replay()

    def drop(reason: DropReason) -> None:
        replay.drops[reason.value] = replay.drops.get(reason.value, 0) + 1

    def count(name: str, n: int) -> None:
        replay.counts[name] = replay.counts.get(name, 0) + n

    session = NatNetProtocol(drop, count)
    pending: dict[int, float] = {}
    for ts, source, datagram in capture.datagrams:
        if source == CLIENT_IP:
            message_id, payload = split_packet(datagram)
            if message_id == MessageId.ECHO_REQUEST:
                pending[decode_echo_request(payload)] = ts  # what our client would have sent
            continue
        replay.samples += session.handle(datagram, ts, pending)
        message_id, payload = split_packet(datagram)
        if message_id == MessageId.FRAMEOFDATA:
            replay.frames.append(decode_frame(payload, FrameLayout.V3, detail=True))
    replay.protocol = session
    return replay


def test_all_518_captured_frames_decode_through_the_reader(capture: Capture) -> None:
    frame_datagrams = [d for _, src, d in capture.datagrams if src == SERVER_IP and d[:2] == b"\x07\x00"]
    assert len(frame_datagrams) == 518
    replay = _replay(capture)
    assert replay.drops == {}
    assert replay.counts["frames"] == 518 and "frame_gaps" not in replay.counts
    assert [s.frame for s in replay.samples] == list(range(162734, 163252))
    assert all(s.name == "RaceQuad" for s in replay.samples[20:])  # named once NAT_MODELDEF arrived
    assert all(s.tracked and s.valid and s.flags == () for s in replay.samples)
    first = replay.samples[0]
    # Motive Y-up (0.174447, 1.447131, -0.734304) -> Z-up (x, -z, y)
    assert first.pos == pytest.approx((0.174447, 0.734304, 1.447131), abs=1e-6)
    assert replay.protocol is not None and replay.protocol.clock.count == 9
    # With the echo clock offset the latency is exposure -> receive: system latency plus transit.
    latencies = [s.latency for s in replay.samples if s.latency is not None]
    assert len(latencies) == 518
    assert 5.0e-3 < statistics.median(latencies) < 9.0e-3


# -- the official sample client's printout -------------------------------------------------------------------


@dataclass
class PrintedFrame:
    frame_id: int
    timestamp: str = ""
    software_ms: str = ""
    system_ms: str = ""
    other_count: int = -1
    other: list[tuple[str, ...]] = field(default_factory=list)
    rb_count: int = -1
    rb_header: tuple[str, str, str] | None = None
    rb_pose: tuple[str, ...] | None = None
    skeleton_count: int = -1
    labeled_count: int = -1
    labeled: list[tuple[str, ...]] = field(default_factory=list)


_F = r"(-?\d+\.\d+)"
_LINE_PATTERNS = {
    "timestamp": re.compile(rf"^Timestamp : {_F}$"),
    "software_ms": re.compile(rf"^Software latency : {_F} milliseconds$"),
    "system_ms": re.compile(rf"^System latency : {_F} milliseconds$"),
}
_OTHER_COUNT = re.compile(r"^Other Markers \[Count=(\d+)\]$")
_OTHER = re.compile(rf"^Other Marker \d+ : {_F}\t{_F}\t{_F}$")
_RB_COUNT = re.compile(r"^Rigid Bodies \[Count=(\d+)\]$")
_RB = re.compile(rf"^Rigid Body \[ID=(\d+)  Error={_F}  Valid=(\d)\]$")
_RB_POSE = re.compile(r"^\t" + r"\t".join([_F] * 7) + "$")
_SKELETONS = re.compile(r"^Skeletons \[Count=(\d+)\]$")
_LM_COUNT = re.compile(r"^Labeled Markers \[Count=(\d+)\]$")
_LM = re.compile(
    r"^Labeled Marker \[ModelID=(\d+), MarkerID=(\d+), Occluded=(\d), PCSolved=(\d), ModelSolved=(\d)\] "
    rf"\[size={_F}\] \[pos={_F},{_F},{_F}\]$"
)


def _parse_sample_client(text: str) -> list[PrintedFrame]:
    frames: list[PrintedFrame] = []
    for line in text.splitlines():
        if line.startswith("FrameID : "):
            frames.append(PrintedFrame(int(line.split(":")[1])))
            continue
        if not frames:
            continue
        cur = frames[-1]
        for attr, pattern in _LINE_PATTERNS.items():
            if m := pattern.match(line):
                setattr(cur, attr, m.group(1))
        if m := _OTHER_COUNT.match(line):
            cur.other_count = int(m.group(1))
        elif m := _OTHER.match(line):
            cur.other.append(m.groups())
        elif m := _RB_COUNT.match(line):
            cur.rb_count = int(m.group(1))
        elif m := _RB.match(line):
            cur.rb_header = (m.group(1), m.group(2), m.group(3))
        elif m := _RB_POSE.match(line):
            cur.rb_pose = m.groups()
        elif m := _SKELETONS.match(line):
            cur.skeleton_count = int(m.group(1))
        elif m := _LM_COUNT.match(line):
            cur.labeled_count = int(m.group(1))
        elif m := _LM.match(line):
            cur.labeled.append(m.groups())
    return frames


def _printed(text: str | tuple[str, ...] | None, value: float | tuple[float, ...]) -> bool:
    """True when ``text`` is ``value`` printed with %.2f.

    Compared as numbers within half a unit of the last digit (plus float slack), because the sample
    client's MSVC printf rounds exact halves such as 1356.125 up where Python's correct rounding gives
    1356.12.
    """
    if text is None:
        return False
    texts = (text,) if isinstance(text, str) else text
    values = (value,) if isinstance(value, float) else value
    return len(texts) == len(values) and all(
        abs(float(t) - v) <= 0.005 + 1e-9 for t, v in zip(texts, values, strict=True)
    )


def test_the_251_printed_frames_match_the_sample_client(natnet_dir: Path, capture: Capture) -> None:
    printed = _parse_sample_client((natnet_dir / "SampleClient_output.txt").read_text())
    assert len(printed) == 251
    assert [p.frame_id for p in printed] == list(range(162734, 162985))
    decoded = {f.frame_number: f for f in _replay(capture).frames}
    frame_payloads = {
        decode_frame(payload, FrameLayout.V3).frame_number: payload
        for _, src, datagram in capture.datagrams
        if src == SERVER_IP and (payload := split_packet(datagram)[1]) and datagram[:2] == b"\x07\x00"
    }
    for p in printed:
        frame = decoded[p.frame_id]
        assert _printed(p.timestamp, frame.timestamp), p.frame_id
        software = software_latency(frame, CAPTURE_FREQUENCY)
        system = system_latency(frame, CAPTURE_FREQUENCY)
        assert software is not None and system is not None
        assert _printed(p.software_ms, software * 1e3), p.frame_id
        assert _printed(p.system_ms, system * 1e3), p.frame_id
        assert p.other_count == len(frame.other_markers)
        assert len(p.other) == len(frame.other_markers)
        assert all(_printed(t, m) for t, m in zip(p.other, frame.other_markers, strict=True))
        assert p.rb_count == len(frame.rigid_bodies) == 1
        rb = frame.rigid_bodies[0]
        assert p.rb_header is not None
        assert (p.rb_header[0], p.rb_header[2]) == (str(rb.id), str(rb.params & 1))
        assert _printed(p.rb_header[1], rb.mean_error)
        assert _printed(p.rb_pose, (rb.x, rb.y, rb.z, rb.qx, rb.qy, rb.qz, rb.qw)), p.frame_id
        assert p.skeleton_count == len(frame.skeletons)
        assert p.labeled_count == len(frame.labeled_markers) == len(p.labeled)
        # the reader's fast path (no marker objects) still reports the wire counts
        fast = dict(
            zip(SECTIONS, decode_frame(frame_payloads[p.frame_id], FrameLayout.V3).counts, strict=True)
        )
        assert (fast["other_markers"], fast["labeled_markers"]) == (p.other_count, p.labeled_count)
        for text, m in zip(p.labeled, frame.labeled_markers, strict=True):
            flags = (m.id >> 16, m.id & 0xFFFF, m.params & 1, (m.params >> 1) & 1, (m.params >> 2) & 1)
            assert tuple(int(t) for t in text[:5]) == flags, p.frame_id
            assert _printed(text[5:], (m.size, m.x, m.y, m.z)), p.frame_id
