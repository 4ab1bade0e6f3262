"""Every channel declares a JSON schema Foxglove can use, and every message written decodes with it."""

import json
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from minitaur_hil.logs import channels
from minitaur_hil.logs.recorder import EpisodeRecorder
from minitaur_hil.robot.scene import base_transform, robot_scene

# One message per channel as the control loop, the supervisor and the drivers produce them: numpy arrays and
# scalars, booleans, NaN (a mocap dropout), optional fields present.
SAMPLES: dict[str, dict[str, Any]] = {
    channels.MOTORS: {
        "episode": 3,
        "step": 4,
        "names": ["FL_L", "FL_R", "BL_L", "BL_R", "FR_L", "FR_R", "BR_L", "BR_R"],
        "q": np.linspace(-1.0, 1.0, 8),
        "qd": np.zeros(8, dtype=np.float32),
        "tau": np.full(8, 0.25),
        "temperature": [31.5] * 8,
        "fault": np.zeros(8, dtype=np.int64),
        "fresh": [True] * 7 + [False],
        "age_s": [0.001] * 8,
        "q_des": np.ones(8),
        "qd_des": np.zeros(8),
        "kp": np.full(8, 3.0),
        "kd": np.full(8, 0.1),
        "tau_ff": np.zeros(8),
    },
    channels.IMU: {
        "roll": np.float32(0.01),
        "pitch": -0.02,
        "roll_rate": 0.3,
        "pitch_rate": float("nan"),
        "t_sample": 12.5,
        "age_s": 0.002,
        "fresh": True,
        "step": 4,
    },
    channels.MOCAP: {
        "frame": 1234,
        "body_id": 1,
        "name": "minitaur",
        "pos": np.array([np.nan, np.nan, np.nan]),
        "quat": [0.0, 0.0, 0.0, 1.0],
        "tracked": False,
        "mean_error": 0.0004,
        "t_mocap": 100.0,
        "t_local": 1.7e9,
        "t_receive": 1.7e9,
        "latency": 0.004,
    },
    channels.BASE_POSE: {
        "frame_id": "world",
        "pose": {
            "position": {"x": 1.0, "y": -0.5, "z": 0.2},
            "orientation": {"x": 0, "y": 0, "z": 0, "w": 1.0},
        },
    },
    # The robot as the loop draws it, from a pose and eight motor angles.
    channels.ROBOT_SCENE: robot_scene(
        np.array([1.0, -0.5, 0.2]), np.array([0.0, 0.0, 0.0, 1.0]), np.full(8, np.pi / 2)
    ),
    channels.TF: base_transform(np.array([1.0, -0.5, 0.2]), np.array([0.0, 0.0, 0.0, 1.0])),
    channels.OBSERVATION: {
        "episode": 3,
        "step": 4,
        "obs": np.arange(12, dtype=np.float32),
        "policy_input": np.zeros(112, dtype=np.float32),
    },
    channels.ACTION: {
        "episode": 3,
        "step": 4,
        "action": np.clip(np.linspace(-1.2, 1.2, 8), -1, 1),
        "q_des": np.zeros(8),
        "deterministic": False,
        "policy_version": 17,
    },
    channels.REWARD: {
        "episode": 3,
        "step": 4,
        "reward": 0.012,
        "terms": {"forward": 0.02, "acceleration": -0.001, "roll": -0.005, "front_legs": 0.0},
        "terminated": False,
        "truncated": False,
    },
    channels.SAFETY: {
        "episode": 3,
        "step": 4,
        "level": "trip",
        "reason": "roll_limit",
        "message": "roll 0.71 rad beyond 0.6 rad",
        "value": 0.71,
        "threshold": 0.6,
        "source": "supervisor",
    },
    channels.TIMING: {
        "episode": 3,
        "step": 4,
        "period_s": 0.02,
        "jitter_s": 0.0003,
        "can_rtt_s": 0.0011,
        "compute_s": 0.0004,
        "overrun": False,
        "missed_replies": 0,
        "policy_s": 0.0002,
    },
}


def _validator(schema: dict[str, Any]) -> Any:
    """A strict draft 2020-12 validator with the format's one exception: ``null`` in a number field (NaN)."""
    number = jsonschema.Draft202012Validator.TYPE_CHECKER.redefine(
        "number",
        lambda checker, value: (
            value is None or jsonschema.Draft202012Validator.TYPE_CHECKER.is_type(value, "number")
        ),
    )
    cls = jsonschema.validators.extend(jsonschema.Draft202012Validator, type_checker=number)
    return cls(schema)


FOXGLOVE_FIELD_TYPES = {"boolean", "string", "number", "integer", "object", "array"}


def _foxglove_definition(schema: dict[str, Any], path: str) -> None:
    """The rules Foxglove's JSON-schema channel parser applies (one ``type`` string per field, ``properties``
    on every object, base64 the only ``contentEncoding``, arrays of plain items); raise where it would."""
    assert schema.get("type") == "object", f"{path}: Foxglove needs type object"
    assert isinstance(schema.get("properties"), dict), f"{path}: Foxglove needs properties"
    for name, field in schema["properties"].items():
        kind = field.get("type")
        assert isinstance(kind, str) and kind in FOXGLOVE_FIELD_TYPES, f"{path}.{name}: type {kind!r}"
        if kind == "string":
            assert field.get("contentEncoding") in (None, "base64"), f"{path}.{name}"
        elif kind == "object":
            _foxglove_definition(field, f"{path}.{name}")
        elif kind == "array":
            items = field["items"]
            assert items.get("type") in {"boolean", "string", "number", "integer", "object"}, (
                f"{path}.{name}[]"
            )
            assert items.get("contentEncoding") is None, f"{path}.{name}[]"
            if items["type"] == "object":
                _foxglove_definition(items, f"{path}.{name}[]")


def _record(tmp_path: Path) -> Path:
    rec = EpisodeRecorder(tmp_path, {"mit_motor.dbc": b'VERSION ""'}, {"config_hash": "x"}, fsync=False)
    rec.start_episode(3, t_ns=1_700_000_000_000_000_000)
    t = 1_700_000_000_000_000_001
    for topic, message in SAMPLES.items():
        rec.log(topic, t, message)
        t += 1
    rec.log_can(t, 0x1F3A5B7C, b"\x00\xff\x10", is_extended=True, is_rx=False)
    rec.log_can(t + 1, 0x008, bytes(range(8)))
    rec.end_episode({"return": 1.5, "steps": 5, "terminated": True, "end_reason": "roll_limit"}, t_ns=t + 2)
    rec.close()
    return tmp_path / "000003.mcap"


@pytest.mark.parametrize("spec", list(channels.CHANNELS.values()), ids=list(channels.CHANNELS))
def test_every_schema_is_a_valid_foxglove_json_schema(spec: channels.ChannelSpec) -> None:
    jsonschema.Draft202012Validator.check_schema(spec.schema)
    _foxglove_definition(spec.schema, spec.topic)
    assert spec.schema["type"] == "object"  # Foxglove requires an object at the top
    assert spec.schema["properties"]["timestamp"]["required"] == ["sec", "nsec"]
    assert "timestamp" in spec.schema["required"]


def test_every_message_decodes_with_the_schema_its_channel_declares(tmp_path: Path) -> None:
    path = _record(tmp_path)
    seen: dict[str, int] = {}
    with path.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None
        for schema, channel, message in reader.iter_messages():
            # The schema as stored in the file, not as the module holds it.
            assert schema is not None and schema.encoding == "jsonschema"
            assert channel.message_encoding == "json"
            decoded = json.loads(message.data)
            _validator(json.loads(schema.data)).validate(decoded)
            assert channels.timestamp_ns(decoded["timestamp"]) == message.log_time
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
    assert set(seen) == set(channels.CHANNELS)  # every channel was exercised
    assert seen[channels.CAN] == 2 and seen[channels.EPISODE] == 2


def test_the_check_rejects_what_breaks_a_schema(tmp_path: Path) -> None:
    validator = _validator(channels.CHANNELS[channels.SAFETY].schema)
    good = {"timestamp": channels.timestamp(5), "level": "trip", "reason": "imu_timeout"}
    validator.validate(good)
    assert not validator.is_valid({**good, "level": "catastrophe"})
    assert not validator.is_valid({"timestamp": channels.timestamp(5), "reason": "x"})
    assert not validator.is_valid({**good, "typo_field": 1})
    assert not validator.is_valid({**good, "reason": None})  # null stands in for NaN numbers only
    assert validator.is_valid({**good, "value": None})
    mocap = _validator(channels.CHANNELS[channels.MOCAP].schema)
    assert not mocap.is_valid(
        {"timestamp": channels.timestamp(5), "pos": None, "quat": [0, 0, 0, 1], "tracked": True}
    )
    assert not mocap.is_valid(
        {"timestamp": channels.timestamp(5), "pos": [1, 2], "quat": [0, 0, 0, 1], "tracked": True}
    )


def test_values_round_trip_nan_as_null(tmp_path: Path) -> None:
    path = _record(tmp_path)
    from minitaur_hil.logs.reader import read_episode

    log = read_episode(path)
    (imu,) = log.topic(channels.IMU)
    assert imu["pitch_rate"] is None and imu["roll"] == pytest.approx(0.01)
    (obs,) = log.topic(channels.OBSERVATION)
    assert obs["obs"] == list(range(12)) and len(obs["policy_input"]) == 112
    (mocap,) = log.topic(channels.MOCAP)
    assert mocap["pos"] == [None, None, None] and mocap["tracked"] is False
    frames = log.topic(channels.CAN)
    assert [(f["id"], f["extended"], f["rx"], f["dlc"], f["hex"]) for f in frames] == [
        (0x1F3A5B7C, True, False, 3, "00ff10"),
        (0x008, False, True, 8, "0001020304050607"),
    ]


def test_the_fast_can_encoder_writes_exactly_what_json_would() -> None:
    import base64

    from minitaur_hil.logs.codec import can_frame_message

    rng = np.random.default_rng(3)
    validator = _validator(channels.CHANNELS[channels.CAN].schema)
    for n in range(200):
        data = rng.integers(0, 256, size=int(rng.integers(0, 9)), dtype=np.uint8).tobytes()
        extended = bool(n % 2)
        ident = int(rng.integers(0, 0x1FFFFFFF if extended else 0x7FF))
        t_ns = int(rng.integers(0, 2**62))
        decoded = json.loads(can_frame_message(t_ns, ident, data, extended, n % 3 == 0))
        assert decoded == {
            "timestamp": channels.timestamp(t_ns),
            "id": ident,
            "extended": extended,
            "rx": n % 3 == 0,
            "dlc": len(data),
            "data": base64.b64encode(data).decode(),
            "hex": data.hex(),
        }
        validator.validate(decoded)
