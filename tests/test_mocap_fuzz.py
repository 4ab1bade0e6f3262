"""Fuzzing the NatNet and Vicon readers: random and mutated datagrams never raise out of the receive path
and never yield a sample unless the datagram passed the consistency gate (docs/reference/natnet.md §14, issue 3 item 6).

More than 10,000 datagrams in all: random bytes with a frame header, and mutations (byte flips, int32
overwrites with boundary values, truncation, extension) of real captured and synthetic 3.x/4.1 frames.
"""

from __future__ import annotations

import struct
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from minitaur_hil.mocap.drops import ParseError
from minitaur_hil.mocap.natnet_client import NatNetClient
from minitaur_hil.mocap.natnet_frame import (
    FrameLayout,
    FrameOfData,
    LabeledMarker,
    MarkerSet,
    RigidBodyData,
    decode_frame,
    encode_frame,
)
from minitaur_hil.mocap.natnet_messages import ServerInfo, split_packet
from minitaur_hil.mocap.vicon import ViconObject, ViconSource, decode_vicon, encode_vicon

SERVER = "127.0.0.1"


def fuzz(max_examples: int) -> settings:
    return settings(
        max_examples=max_examples,
        deadline=None,
        database=None,
        derandomize=True,  # the same examples in CI and locally: a failure here is reproducible
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )


BOUNDARY_INTS = [0, 1, -1, 2, 37, 38, 46, 54, 255, 65535, 2**31 - 1, -(2**31), 10_000, -38]


def _synthetic_frames() -> list[tuple[FrameLayout, bytes]]:
    body = RigidBodyData(3, 0.1, 1.2, -0.4, 0.0, 0.0, 0.0, 1.0, 0.0004, 1)
    marker = LabeledMarker(3 << 16 | 1, 0.1, 1.2, -0.4, 0.02, 10, 0.0002)
    frame = FrameOfData(
        frame_number=1234,
        rigid_bodies=(body, body._replace(id=4, params=0)),
        timestamp=10.28,
        stamp_mid_exposure=1_000_000,
        stamp_data_received=1_030_000,
        stamp_transmit=1_040_000,
        marker_sets=(MarkerSet("robot", ((0.1, 0.2, 0.3),)),),
        other_markers=((0.5, 0.5, 0.5),),
        labeled_markers=(marker,),
        precision_timestamp=(1, 2),
    )
    return [(layout, encode_frame(frame, layout)) for layout in FrameLayout]


def _seeds(fixtures: Path) -> list[tuple[FrameLayout, bytes]]:
    seeds = _synthetic_frames()
    for name in ("mocapframe_packet_v3.bin", "mocapframe_packet_occluded_v3.bin"):
        seeds.append((FrameLayout.V3, (fixtures / "natnet" / name).read_bytes()))
    return seeds


SEEDS = _seeds(Path(__file__).resolve().parent / "fixtures")


def _client(layout: FrameLayout) -> NatNetClient:
    c = NatNetClient(SERVER, 1510)
    version = (4, 1, 0, 0) if layout is FrameLayout.V41 else (3, 0, 0, 0)
    c.handle_datagram(
        ServerInfo("Motive", (1, 0, 0, 0), version, 10_000_000, 1511, False, "239.255.42.99").encode(),
        SERVER,
        0.0,
    )
    return c


def _gate(datagram: bytes, layout: FrameLayout) -> FrameOfData | None:
    """The oracle: the frame that passes the consistency gate with either layout, else None."""
    try:
        message_id, payload = split_packet(datagram)
    except ParseError:
        return None
    if message_id != 7:
        return None
    for candidate in (layout, layout.other):
        try:
            return decode_frame(payload, candidate)
        except ParseError:
            continue
    return None


def _check(datagram: bytes, layout: FrameLayout) -> None:
    c = _client(layout)
    c.handle_datagram(datagram, SERVER, 1.0)  # must not raise
    samples = c.drain()
    assert "internal_error" not in c.drops, c.drops
    accepted = _gate(datagram, layout)
    if accepted is None:
        assert samples == []
        if datagram[:2] == b"\x07\x00" or len(datagram) < 4:
            assert sum(c.drops.values()) >= 1  # every rejected frame is counted
    else:
        assert [s.body_id for s in samples] == [b.id for b in accepted.rigid_bodies]
        assert all(s.frame == accepted.frame_number for s in samples)
        for s, b in zip(samples, accepted.rigid_bodies, strict=True):
            assert s.tracked == (b.tracked and s.valid)


@st.composite
def mutated(draw: st.DrawFn) -> tuple[FrameLayout, bytes]:
    layout, seed = draw(st.sampled_from(SEEDS))
    data = bytearray(seed)
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["flip", "int32", "truncate", "extend", "header"]))
        if kind == "flip" and data:
            i = draw(st.integers(0, len(data) - 1))
            data[i] = draw(st.integers(0, 255))
        elif kind == "int32" and len(data) >= 8:
            i = draw(st.integers(4, len(data) - 4))
            value = draw(st.one_of(st.sampled_from(BOUNDARY_INTS), st.integers(-(2**31), 2**31 - 1)))
            data[i : i + 4] = struct.pack("<i", value)
        elif kind == "truncate" and data:
            del data[draw(st.integers(0, len(data) - 1)) :]
        elif kind == "extend":
            data += draw(st.binary(max_size=16))
        elif kind == "header" and len(data) >= 4:
            keep = draw(st.booleans())
            n = len(data) - 4 if keep else draw(st.integers(0, 65535))
            data[0:4] = struct.pack("<HH", 7, n)
    return layout, bytes(data)


@fuzz(7_000)
@given(mutated())
def test_mutated_frames_never_raise_and_never_yield_from_a_failed_parse(
    case: tuple[FrameLayout, bytes],
) -> None:
    layout, datagram = case
    _check(datagram, layout)


@st.composite
def random_datagram(draw: st.DrawFn) -> bytes:
    body = draw(st.binary(max_size=400))
    if draw(st.booleans()):  # a plausible header, so the frame decoder itself gets exercised
        message_id = draw(st.sampled_from([7, 7, 7, 1, 5, 13, 3, 100, 256, 999]))
        return struct.pack("<HH", message_id, len(body)) + body
    return body


@fuzz(3_000)
@given(random_datagram(), st.sampled_from(list(FrameLayout)))
def test_random_datagrams_never_raise(datagram: bytes, layout: FrameLayout) -> None:
    _check(datagram, layout)


@fuzz(1_000)
@given(st.binary(max_size=600))
def test_random_vicon_datagrams_never_raise(datagram: bytes) -> None:
    source = ViconSource("127.0.0.1", 0)
    source.handle_datagram(datagram, "127.0.0.1", 1.0)
    samples = source.drain()
    assert "internal_error" not in source.drops
    try:
        _, objects = decode_vicon(datagram)
    except ParseError:
        assert samples == [] and sum(source.drops.values()) == 1
    else:
        assert [s.name for s in samples] == [o.name for o in objects]


def test_vicon_round_trip_is_exact() -> None:
    objects = [
        ViconObject("robot", (1.5, -2.0, 300.0), (0.1, -0.2, 0.3)),
        ViconObject("box", (0, 0, 0), (0, 0, 0)),
    ]
    frame, decoded = decode_vicon(encode_vicon(77, objects))
    assert frame == 77 and decoded == objects


@pytest.mark.parametrize(("layout", "seed"), SEEDS)
def test_unmutated_seeds_pass_the_gate(layout: FrameLayout, seed: bytes) -> None:
    assert _gate(seed, layout) is not None
    c = _client(layout)
    c.handle_datagram(seed, SERVER, 1.0)
    assert len(c.drain()) >= 1 and c.drops == {}
