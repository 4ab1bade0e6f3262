"""One test per malformed-input case of docs/reference/natnet.md §14, through the reader's receive path.

Datagrams go into an unstarted :class:`NatNetClient` via ``handle_datagram`` (what its receive thread
calls for every datagram), so the drop counters, flags and published samples are the user-visible ones.
"""

from __future__ import annotations

import math
import struct

import pytest

from minitaur_hil.mocap.natnet_client import NatNetClient
from minitaur_hil.mocap.natnet_frame import (
    FRAME_PARAM_MODELS_CHANGED,
    FrameLayout,
    FrameOfData,
    RigidBodyData,
    encode_frame,
)
from minitaur_hil.mocap.natnet_messages import ServerInfo, packet
from minitaur_hil.mocap.sample import MocapSample

SERVER = "127.0.0.1"
F = 10_000_000


def rb(body_id: int = 1, pos: tuple[float, float, float] = (0.1, 0.2, 0.3), **kw: float) -> RigidBodyData:
    quat = (kw.get("qx", 0.0), kw.get("qy", 0.0), kw.get("qz", 0.0), kw.get("qw", 1.0))
    params = int(kw.get("params", 1))
    return RigidBodyData(body_id, *pos, *quat, kw.get("mean_error", 0.001), params)


def frame(
    number: int = 1,
    bodies: tuple[RigidBodyData, ...] = (),
    layout: FrameLayout = FrameLayout.V41,
    *,
    mid: int = 100 * F,
    transmit: int = 100 * F + 40_000,
    precision: tuple[int, int] | None = (0, 0),
    params: int = 0,
) -> bytes:
    bodies = bodies or (rb(),)
    return encode_frame(
        FrameOfData(
            number,
            bodies,
            number / 120,
            mid,
            max(0, transmit - 1000),
            transmit,
            params,
            precision_timestamp=precision,
        ),
        layout,
    )


def server_info(version: tuple[int, int, int, int] = (4, 1, 0, 0)) -> bytes:
    return ServerInfo("Motive", (3, 1, 0, 0), version, F, 1511, False, "239.255.42.99").encode()


def client(version: tuple[int, int, int, int] | None = (4, 1, 0, 0), **kw: object) -> NatNetClient:
    c = NatNetClient(SERVER, 1510, **kw)  # type: ignore[arg-type]
    if version is not None:
        c.handle_datagram(server_info(version), SERVER, 1.0)
    return c


def feed(c: NatNetClient, *datagrams: bytes, t: float = 2.0) -> list[MocapSample]:
    for d in datagrams:
        c.handle_datagram(d, SERVER, t)
    return c.drain()


def test_01_empty_and_short_datagrams_are_dropped_and_counted() -> None:
    c = client()
    assert feed(c, b"", b"\x07", b"\x07\x00\x10") == []
    assert c.drops == {"short_datagram": 3}


def test_02_ndatabytes_beyond_the_datagram_is_truncation() -> None:
    c = client()
    good = frame()
    assert feed(c, good[:-1], good[: len(good) // 2]) == []
    assert c.drops == {"truncated": 2}


def test_03_bytes_after_ndatabytes_are_ignored() -> None:
    c = client()
    samples = feed(c, frame() + b"\0\0garbage", packet(3, struct.pack("<f", 120.0)) + b"\0" * 10)
    assert len(samples) == 1 and c.drops == {}


def test_04_unknown_ids_are_counted_and_0x100_ignored() -> None:
    c = client()
    assert feed(c, packet(77, b"xx"), packet(0x100), packet(100)) == []
    assert c.drops == {"unknown_message": 1}
    assert c.counters["ignored_messages"] == 2


def test_05_frames_before_server_info_need_a_configured_version() -> None:
    unconfigured = client(version=None)
    assert feed(unconfigured, frame()) == []
    assert unconfigured.drops == {"no_server_info": 1}
    configured = NatNetClient(SERVER, 1510, version=(4, 1))
    assert len(feed(configured, frame())) == 1 and configured.drops == {}


def _patch_i32(datagram: bytes, offset: int, value: int) -> bytes:
    return datagram[:offset] + struct.pack("<i", value) + datagram[offset + 4 :]


# Offsets in a 4.1 frame: header 4, frame number 4, marker-set count at 8 and its byte count at 12.
def test_06_negative_counts_reject_the_frame() -> None:
    c = client()
    assert feed(c, _patch_i32(frame(), 8, -1)) == []
    assert c.drops == {"negative_count": 1}


def test_07_absurd_counts_are_checked_before_looping() -> None:
    c = client()
    # rigid-body count field: after marker sets (n, bytes) and other markers (n, bytes)
    assert feed(c, _patch_i32(frame(), 24, 2**31 - 1), _patch_i32(frame(), 8, 10_000)) == []
    assert c.drops == {"absurd_count": 2}


@pytest.mark.parametrize("value", [-4, 10_000, 37])
def test_08_wrong_41_byte_counts_reject_the_frame(value: int) -> None:
    c = client()
    # the rigid-body section's byte count (38 for one body)
    assert feed(c, _patch_i32(frame(), 28, value)) == []
    assert c.drops == {"byte_count_mismatch": 1}


def _frame_with_marker_set(name: bytes) -> bytes:
    body = struct.pack("<i", 1) + name + struct.pack("<i", 0)
    v3 = frame(layout=FrameLayout.V3, precision=None)
    # 3.x: frame number, then marker-set count (0) at offset 8: put one set there.
    return _with_payload(v3[:8] + body + v3[12:])


def _with_payload(datagram: bytes) -> bytes:
    return struct.pack("<HH", 7, len(datagram) - 4) + datagram[4:]


def test_09_bad_names_are_bounded_and_invalid_utf8_replaced() -> None:
    c = client((3, 1, 0, 0))
    assert feed(c, _frame_with_marker_set(b"x" * 300 + b"\0")) == []
    unterminated = struct.pack("<ii", 5, 1) + b"name running to the end of the datagram"
    assert feed(c, packet(7, unterminated)) == []
    assert c.drops == {"bad_string": 2}
    samples = feed(c, _frame_with_marker_set(b"caf\xe9\xff\0"))
    assert len(samples) == 1 and c.drops == {"bad_string": 2}


def test_10_wrong_version_tries_the_other_layout_once_and_counts_it() -> None:
    c = client((3, 1, 0, 0))
    samples = feed(c, frame(layout=FrameLayout.V41))
    assert len(samples) == 1 and c.counters["version_mismatch"] == 1
    # a payload that fits neither layout is rejected
    bad = frame(2, layout=FrameLayout.V3, precision=None)
    bad = _with_payload(bad + b"\0" * 5)
    assert feed(c, bad) == []
    assert c.drops == {"length_mismatch": 1}


@pytest.mark.parametrize(
    "body",
    [
        rb(pos=(math.nan, 0.0, 0.0)),
        rb(pos=(math.inf, 0.0, 0.0)),
        rb(pos=(0.0, 2e3, 0.0)),
        rb(qw=math.nan),
        rb(qw=0.0),
        rb(mean_error=-1.0),
        rb(mean_error=math.nan),
    ],
)
def test_11_implausible_poses_are_marked_invalid(body: RigidBodyData) -> None:
    c = client()
    (sample,) = feed(c, frame(bodies=(body,)))
    assert not sample.valid and not sample.tracked
    assert "invalid_pose" in sample.flags


def test_12_tracking_valid_clear_marks_a_stale_pose_untracked() -> None:
    c = client()
    (sample,) = feed(c, frame(bodies=(rb(params=0),)))
    assert sample.valid and not sample.tracked and sample.flags == ("untracked",)


def test_13_duplicate_ids_and_jumps_are_flagged() -> None:
    c = client()
    a, b = feed(c, frame(1, (rb(1), rb(1, pos=(1.0, 0.0, 0.0)))))
    assert a.flags == b.flags == ("duplicate_id",)
    feed(c, frame(2, (rb(5, pos=(0.0, 0.0, 0.0)),)))
    (jumped,) = feed(c, frame(3, (rb(5, pos=(2.0, 0.0, 0.0)),)))
    assert jumped.flags == ("jump",) and jumped.tracked


def test_14_frame_repeats_regressions_gaps_and_wrap() -> None:
    c = client()
    feed(c, frame(10), frame(10), frame(9), frame(13))
    assert c.drops == {"duplicate_frame": 1, "stale_frame": 1}
    assert c.counters["frame_gaps"] == 1 and c.counters["frames_missed"] == 2
    wrap = client()
    got = feed(wrap, frame(2**31 - 1), frame(-(2**31)))
    assert [s.frame for s in got] == [2**31 - 1, -(2**31)] and wrap.drops == {}


def test_15_unusable_stamps_leave_the_latency_unknown() -> None:
    c = client()
    (ok,) = feed(c, frame(1))
    assert ok.latency == pytest.approx(0.004)
    (zero,) = feed(c, frame(2, mid=0, transmit=0))
    (underflow,) = feed(c, frame(3, mid=200 * F, transmit=200 * F - 5))
    (regressed,) = feed(c, frame(4, mid=50 * F, transmit=50 * F + 10))
    for sample in (zero, underflow, regressed):
        assert sample.latency is None and sample.t_local == sample.t_receive


@pytest.mark.parametrize("version", [(0, 0, 0, 0), (5, 0, 0, 0), (2, 9, 0, 0)])
def test_16_unsupported_versions_are_refused_unless_configured(version: tuple[int, int, int, int]) -> None:
    c = client(version)
    assert c.server_info is None and c.drops == {"unsupported_version": 1}
    assert feed(c, frame()) == [] and c.drops["no_server_info"] == 1
    configured = NatNetClient(SERVER, 1510, version=(4, 1))
    configured.handle_datagram(server_info(version), SERVER, 1.0)
    assert len(feed(configured, frame())) == 1


def test_17_datagrams_from_another_address_are_filtered() -> None:
    c = client()
    c.handle_datagram(frame(), "127.0.0.2", 2.0)
    assert c.drain() == [] and c.drops == {"foreign_source": 1}


def test_18_the_41_suffix_is_accepted_with_and_without_the_precision_stamp() -> None:
    c = client()
    samples = feed(c, frame(1, precision=(12, 34)), frame(2, precision=None))
    assert [s.frame for s in samples] == [1, 2] and c.drops == {}


def test_19_short_server_info_is_refused_and_garbage_after_the_name_ignored() -> None:
    c = client(version=None)
    full = server_info()
    c.handle_datagram(packet(1, full[4:268]), SERVER, 1.0)
    assert c.server_info is None and c.drops == {"bad_server_info": 1}
    garbage = ServerInfo(
        "x", (3, 1, 0, 0), (4, 1, 0, 0), F, 1511, False, "239.255.42.99", b"Motive\0" + b"\xaa" * 249
    ).encode()
    c.handle_datagram(garbage, SERVER, 1.0)
    assert c.server_info is not None and c.server_info.name == "Motive"


def test_models_changed_flag_asks_for_new_model_definitions() -> None:
    c = client()
    c.protocol.modeldef_wanted = False
    c.protocol.modeldef_received = True
    feed(c, frame(1, params=FRAME_PARAM_MODELS_CHANGED))
    assert c.protocol.modeldef_wanted


def test_latency_uses_the_echo_clock_offset_when_there_is_one() -> None:
    c = client()
    # server clock = local + 100 s (an echo with a 0.2 ms round trip, stamped in the middle)
    assert c.protocol.clock.add(10.0, 10.0002, int(110.0001 * F), F)
    (sample,) = feed(c, frame(1, mid=111 * F, transmit=111 * F + 40_000), t=11.01)
    assert sample.t_local == pytest.approx(11.0, abs=1e-6)  # exposure at server 111 s = local 11 s
    assert sample.latency == pytest.approx(0.01, abs=1e-6)
    assert sample.t_mocap == pytest.approx(1 / 120)
