"""Exports: CAN frames as a candump log that re-decodes through the DBC to the same values; CSV per channel."""

import csv
import re
import uuid
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from minitaur_hil.logs import channels
from minitaur_hil.logs.can_tap import RecorderListener
from minitaur_hil.logs.export import export_candump, export_csv
from minitaur_hil.logs.reader import read_episode
from minitaur_hil.logs.recorder import EpisodeRecorder
from minitaur_hil.resources import read_data_text
from tests.helpers import wait_until

# candump -L as can-utils writes and reads it: (sec.usec) iface id#data, 3 or 8 hex digits of id.
CANDUMP_LINE = re.compile(r"^\((\d+)\.(\d{6})\) (\S+) ([0-9A-F]{3}|[0-9A-F]{8})#((?:[0-9A-F]{2})*)( [RT])?$")


@pytest.fixture(scope="module")
def mit_db() -> Any:
    import cantools

    try:
        text = read_data_text("drivers", "mit_motor.dbc")
    except FileNotFoundError:
        pytest.skip("drivers/mit_motor.dbc is not there yet")
    return cantools.database.load_string(text, database_format="dbc")


def _frames(db: Any) -> list[tuple[int, bytes, dict[str, float], bool]]:
    """MIT commands (sent) and replies (received) for every motor, encoded by cantools from the DBC."""
    rng = np.random.default_rng(8)
    frames: list[tuple[int, bytes, dict[str, float], bool]] = []
    reply = db.get_message_by_name("MIT_REPLY")
    commands = sorted((m for m in db.messages if m.name.startswith("MIT_CMD_")), key=lambda m: m.frame_id)
    assert len(commands) == 8
    for cycle in range(5):
        for command in commands:
            values = {
                "p_des": float(rng.uniform(-3, 3)),
                "v_des": float(rng.uniform(-10, 10)),
                "kp": float(rng.uniform(0, 50)),
                "kd": float(rng.uniform(0, 2)),
                "t_ff": float(rng.uniform(-2, 2)),
            }
            frames.append((command.frame_id, command.encode(values), values, False))
            state = {
                "motor_id": command.frame_id,
                "position": float(rng.uniform(-3, 3)),
                "velocity": float(rng.uniform(-10, 10)),
                "torque": float(rng.uniform(-5, 5)),
                "temperature": 30 + cycle,
                "error": 0,
            }
            frames.append((reply.frame_id, reply.encode(state), state, True))
    return frames


def test_candump_export_re_decodes_through_the_dbc_to_the_same_values(tmp_path: Path, mit_db: Any) -> None:
    frames = _frames(mit_db)
    rec = EpisodeRecorder(
        tmp_path / "episodes", {"mit_motor.dbc": read_data_text("drivers", "mit_motor.dbc").encode()}
    )
    rec.start_episode(0, t_ns=1_700_000_000_000_000_000)
    times = [1_700_000_000_000_000_000 + 2_500_123 * i for i in range(len(frames))]
    for t_ns, (frame_id, data, _, is_rx) in zip(times, frames, strict=True):
        rec.log_can(t_ns, frame_id, data, is_extended=False, is_rx=is_rx)
    rec.end_episode({}, t_ns=times[-1] + 1)
    rec.close()

    out = tmp_path / "can.log"
    assert export_candump(tmp_path / "episodes" / "000000.mcap", out, interface="can0") == len(frames)
    lines = out.read_text().splitlines()
    assert len(lines) == len(frames)
    assert all(CANDUMP_LINE.match(line) for line in lines), lines[:3]

    read_back = list(can.LogReader(out))
    assert len(read_back) == len(frames)
    for msg, t_ns, (frame_id, data, values, is_rx) in zip(read_back, times, frames, strict=True):
        assert msg.arbitration_id == frame_id and not msg.is_extended_id
        assert msg.is_rx == is_rx and msg.channel == "can0"
        assert bytes(msg.data) == data
        assert round(msg.timestamp * 1e6) == t_ns // 1000  # exact to the microsecond
        decoded = mit_db.decode_message(msg.arbitration_id, bytes(msg.data), decode_choices=False)
        assert decoded == mit_db.decode_message(frame_id, data, decode_choices=False)
        for name, value in values.items():  # the values encoded, to within the DBC's resolution
            signal = mit_db.get_message_by_frame_id(frame_id).get_signal_by_name(name)
            assert decoded[name] == pytest.approx(value, abs=signal.scale)


def test_frames_tapped_from_a_virtual_bus_export_like_candump(tmp_path: Path, mit_db: Any) -> None:
    channel = f"logs-{uuid.uuid4().hex}"
    frames = _frames(mit_db)[:16]
    rec = EpisodeRecorder(tmp_path, fsync=False)
    rec.start_episode(1)
    with (
        can.Bus(interface="virtual", channel=channel, receive_own_messages=False) as sender,
        can.Bus(interface="virtual", channel=channel) as tapped,
    ):
        command_ids = {frame_id for frame_id, _, _, is_rx in frames if not is_rx}
        notifier = can.Notifier(tapped, [RecorderListener(rec, sent_ids=command_ids)], timeout=0.05)
        try:
            for frame_id, data, _, _ in frames:
                sender.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
            sent = can.Message(arbitration_id=0x1ABCDE0, data=b"\x01\x02", is_extended_id=True)
            sender.send(sent)

            def handed_over() -> bool:  # the notifier thread hands every frame over
                assert rec.flush()
                return len(read_episode_part(tmp_path)) >= len(frames) + 1

            wait_until(handed_over, what="every frame in the log", interval_s=0.01)
        finally:
            notifier.stop()
    rec.end_episode({})
    rec.close()
    out = tmp_path / "tap.log"
    assert (
        export_candump(tmp_path / "000001.mcap", out, interface="vcan0", direction=False) == len(frames) + 1
    )
    read_back = list(can.LogReader(out))
    assert [(m.arbitration_id, bytes(m.data)) for m in read_back[:-1]] == [(f, d) for f, d, _, _ in frames]
    logged = read_episode(tmp_path / "000001.mcap").topic(channels.CAN)
    assert [f["rx"] for f in logged[:-1]] == [is_rx for _, _, _, is_rx in frames]  # commands marked as sent
    assert read_back[-1].is_extended_id and read_back[-1].arbitration_id == 0x1ABCDE0
    assert all(CANDUMP_LINE.match(line) for line in out.read_text().splitlines())


def read_episode_part(folder: Path) -> list[dict[str, Any]]:
    """The /can frames on disk so far (the file is still .part while the episode runs)."""
    (part,) = folder.glob("*.mcap.part")
    return read_episode(part, topics=[channels.CAN]).topic(channels.CAN)


def test_csv_export_has_one_file_per_channel_with_flattened_fields(tmp_path: Path) -> None:
    rec = EpisodeRecorder(tmp_path, fsync=False)
    rec.start_episode(2, t_ns=10)
    for step in range(4):
        rec.log(
            channels.MOTORS,
            100 + step,
            {"step": step, "q": np.arange(8) * 0.1 * step, "qd": [0.0] * 8, "tau": [float("nan")] * 8},
        )
        rec.log(
            channels.REWARD, 100 + step, {"step": step, "reward": step / 2, "terms": {"forward": step / 4}}
        )
    rec.end_episode({"steps": 4}, t_ns=200)
    rec.close()
    written = export_csv(tmp_path / "000002.mcap", tmp_path / "csv")
    assert set(written) == {channels.MOTORS, channels.REWARD, channels.EPISODE}
    with written[channels.MOTORS].open() as stream:
        rows = list(csv.DictReader(stream))
    assert [int(r["log_time_ns"]) for r in rows] == [100, 101, 102, 103]
    assert [float(r["q[3]"]) for r in rows] == pytest.approx([0.0, 0.3, 0.6, 0.9])
    assert {r["tau[0]"] for r in rows} == {"nan"}
    with written[channels.REWARD].open() as stream:
        rewards = list(csv.DictReader(stream))
    assert [float(r["terms.forward"]) for r in rewards] == [0.0, 0.25, 0.5, 0.75]
    assert rewards[0]["timestamp.nsec"] == "100"
