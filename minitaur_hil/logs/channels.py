"""The channels of an episode log: topic names and the JSON schemas that Foxglove displays.

Every channel is a JSON-schema channel (schema encoding ``jsonschema``, message encoding ``json``), so a file
opens in Foxglove with plottable fields (``/motors.q[3]``, ``/imu.roll``). Conventions shared by all schemas:

- ``timestamp`` is ``{"sec": int, "nsec": int}`` (Foxglove's time type); the recorder fills it from the
  ``t_ns`` given to :meth:`EpisodeRecorder.log` when the message has none.
- A ``number`` field holds ``null`` where the value was NaN or infinite: JSON cannot carry them, and a NaN
  mocap pose is a real fault the log must keep; the reader turns ``null`` back into NaN. The schemas still
  say ``"type": "number"``, not ``["number", "null"]``: Foxglove builds its message definition from each
  field's single ``type`` string (and every object's ``properties``) and rejects a channel whose schema has
  type lists, so ``null`` is this file format's one documented exception to its schemas.
- Arrays are per motor in the emulator's motor order (the drivers' ``default_motor_configs()``).
- ``episode`` and ``step`` tie a message to a control step: step ``k`` of ``/observation`` is s_k (T+1 of them,
  the last is s_T), step ``k`` of ``/action`` and ``/reward`` is a_k and r_k (T of them).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any, Final

SCHEMA_ENCODING: Final = "jsonschema"
MESSAGE_ENCODING: Final = "json"

MOTORS: Final = "/motors"
IMU: Final = "/imu"
MOCAP: Final = "/mocap"
BASE_POSE: Final = "/base_pose"
ROBOT_SCENE: Final = "/robot_scene"
TF: Final = "/tf"
#: The robot's frame in ``/tf`` (world → base), which the layout's 3D panel follows.
BASE_FRAME: Final = "base"
OBSERVATION: Final = "/observation"
ACTION: Final = "/action"
REWARD: Final = "/reward"
SAFETY: Final = "/safety"
TIMING: Final = "/timing"
CAN: Final = "/can"
EPISODE: Final = "/episode"

SAFETY_LEVELS: Final = ("info", "warning", "trip")
EPISODE_EVENTS: Final = ("start", "end")

_TIME: dict[str, Any] = {
    "type": "object",
    "title": "time",
    "description": "Time on the common clock (ns since the Unix epoch), split as Foxglove expects.",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
    },
    "required": ["sec", "nsec"],
    "additionalProperties": False,
}
_NUM: dict[str, Any] = {"type": "number"}
_INT: dict[str, Any] = {"type": "integer"}
_BOOL: dict[str, Any] = {"type": "boolean"}
_STR: dict[str, Any] = {"type": "string"}


def _num(description: str) -> dict[str, Any]:
    return {**_NUM, "description": description}


def _nums(description: str, length: int | None = None) -> dict[str, Any]:
    schema: dict[str, Any] = {"type": "array", "items": _NUM, "description": description}
    if length is not None:
        schema["minItems"] = length
        schema["maxItems"] = length
    return schema


def _array(items: dict[str, Any], description: str) -> dict[str, Any]:
    return {"type": "array", "items": items, "description": description}


def _object(
    title: str,
    description: str,
    properties: dict[str, Any],
    required: list[str],
    *,
    additional: bool | dict[str, Any] = False,
) -> dict[str, Any]:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "type": "object",
        "title": title,
        "description": description,
        "properties": {"timestamp": _TIME, **properties},
        "required": ["timestamp", *required],
        "additionalProperties": additional,
    }


@dataclass(frozen=True)
class ChannelSpec:
    """One channel: its topic, the schema's name and the JSON schema itself."""

    topic: str
    schema_name: str
    schema: dict[str, Any]
    description: str

    def schema_bytes(self) -> bytes:
        """The schema as it is stored in the MCAP Schema record (UTF-8 JSON)."""
        return json.dumps(self.schema, sort_keys=True).encode()


_VECTOR3: dict[str, Any] = {
    "type": "object",
    "properties": {"x": _NUM, "y": _NUM, "z": _NUM},
    "required": ["x", "y", "z"],
}
_POSE: dict[str, Any] = {
    "type": "object",
    "properties": {
        "position": _VECTOR3,
        "orientation": {
            "type": "object",
            "properties": {"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM},
            "required": ["x", "y", "z", "w"],
        },
    },
    "required": ["position", "orientation"],
}
_COLOUR: dict[str, Any] = {
    "type": "object",
    "properties": {"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM},
    "required": ["r", "g", "b", "a"],
}
_PRIMITIVE: dict[str, Any] = {  # Foxglove's CubePrimitive and SpherePrimitive
    "type": "object",
    "properties": {"pose": _POSE, "size": _VECTOR3, "color": _COLOUR},
    "required": ["pose", "size", "color"],
}
_LINE: dict[str, Any] = {  # Foxglove's LinePrimitive
    "type": "object",
    "properties": {
        "type": {**_INT, "description": "0 line strip"},
        "pose": _POSE,
        "thickness": _NUM,
        "scale_invariant": _BOOL,
        "points": _array(_VECTOR3, "hip, knee, toe, knee, hip"),
        "color": _COLOUR,
        "colors": _array(_COLOUR, "unused"),
        "indices": _array(_INT, "unused"),
    },
    "required": ["type", "pose", "thickness", "points", "color"],
}

_EPISODE_STEP: dict[str, Any] = {
    "episode": {**_INT, "description": "episode index"},
    "step": {**_INT, "minimum": 0, "description": "control step within the episode"},
}

_SPECS: tuple[ChannelSpec, ...] = (
    ChannelSpec(
        MOTORS,
        "minitaur_hil.MotorStates",
        _object(
            "MotorStates",
            "State of every motor after one bus cycle (joint side: direction and offset applied), "
            "optionally with the command sent in that cycle.",
            {
                "names": _array(_STR, "motor names"),
                "q": _nums("joint angle, rad"),
                "qd": _nums("joint velocity, rad/s"),
                "tau": _nums("joint torque, N m"),
                "temperature": _nums("motor temperature, °C"),
                "fault": _array(_INT, "firmware fault code, 0 = none"),
                "fresh": _array(_BOOL, "a reply arrived in this cycle"),
                "age_s": _nums("age of the state, s"),
                "q_des": _nums("commanded angle, rad"),
                "qd_des": _nums("commanded velocity, rad/s"),
                "kp": _nums("commanded stiffness, N m/rad"),
                "kd": _nums("commanded damping, N m s/rad"),
                "tau_ff": _nums("commanded feed-forward torque, N m"),
                **_EPISODE_STEP,
            },
            ["q", "qd", "tau"],
        ),
        "motor states (and commands) per bus cycle",
    ),
    ChannelSpec(
        IMU,
        "minitaur_hil.ImuSample",
        _object(
            "ImuSample",
            "Base attitude and rates from the CAN IMU.",
            {
                "roll": _num("rad"),
                "pitch": _num("rad"),
                "roll_rate": _num("rad/s"),
                "pitch_rate": _num("rad/s"),
                "t_sample": _num("sample time reported by the IMU, s"),
                "age_s": _num("age of the sample when read, s"),
                "fresh": _BOOL,
                **_EPISODE_STEP,
            },
            ["roll", "pitch", "roll_rate", "pitch_rate"],
        ),
        "IMU samples",
    ),
    ChannelSpec(
        MOCAP,
        "minitaur_hil.MocapSample",
        _object(
            "MocapSample",
            "One rigid-body pose from motion capture, robot Z-up world frame.",
            {
                "frame": {**_INT, "description": "mocap frame number"},
                "body_id": _INT,
                "name": _STR,
                "pos": _nums("x, y, z in metres", 3),
                "quat": _nums("x, y, z, w", 4),
                "tracked": _BOOL,
                "mean_error": _num("marker error, m"),
                "t_mocap": _num("mocap server time, s"),
                "t_local": _num("server time mapped to the common clock, s"),
                "t_receive": _num("receive time on the common clock, s"),
                "latency": _num("s"),
                "age_s": _num(
                    "how old the pose was when the control loop used it (what the mocap_stale watchdog judges), s"
                ),
            },
            ["pos", "quat", "tracked"],
        ),
        "mocap poses",
    ),
    ChannelSpec(
        BASE_POSE,
        # Foxglove's own schema name: its 3D panel draws the pose with no configuration.
        "foxglove.PoseInFrame",
        _object(
            "PoseInFrame",
            "The tracked base pose from mocap as Foxglove's PoseInFrame, in the world frame (Z up).",
            {
                "frame_id": {**_STR, "description": "the frame of the pose: 'world'"},
                "pose": {
                    "type": "object",
                    "properties": {
                        "position": {
                            "type": "object",
                            "properties": {"x": _NUM, "y": _NUM, "z": _NUM},
                            "required": ["x", "y", "z"],
                        },
                        "orientation": {
                            "type": "object",
                            "properties": {"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM},
                            "required": ["x", "y", "z", "w"],
                        },
                    },
                    "required": ["position", "orientation"],
                },
            },
            ["frame_id", "pose"],
        ),
        "the base pose for Foxglove's 3D panel",
    ),
    ChannelSpec(
        TF,
        # Foxglove's own schema name: the 3D panel can follow the robot's frame ("base").
        "foxglove.FrameTransforms",
        _object(
            "FrameTransforms",
            "The tracked base pose as the transform world → base, for a 3D view that follows the robot.",
            {
                "transforms": _array(
                    {
                        "type": "object",
                        "properties": {
                            "timestamp": _TIME,
                            "parent_frame_id": {**_STR, "description": "'world'"},
                            "child_frame_id": {**_STR, "description": "'base'"},
                            "translation": _VECTOR3,
                            "rotation": _POSE["properties"]["orientation"],
                        },
                        "required": [
                            "timestamp",
                            "parent_frame_id",
                            "child_frame_id",
                            "translation",
                            "rotation",
                        ],
                    },
                    "one transform, world → base",
                ),
            },
            ["transforms"],
        ),
        "the robot's frame for Foxglove's 3D panel to follow",
    ),
    ChannelSpec(
        ROBOT_SCENE,
        # Foxglove's own schema name: its 3D panel draws the entities with no configuration.
        "foxglove.SceneUpdate",
        _object(
            "SceneUpdate",
            "The whole robot as Foxglove's SceneUpdate, in the world frame (Z up): the chassis as a box at the "
            "base pose, each leg as a line strip hip → knee → toe → knee → hip from the legs' forward "
            "kinematics on the measured motor angles, each toe as a sphere.",
            {
                "deletions": _array(
                    {"type": "object", "properties": {}}, "none: the one entity is replaced each step"
                ),
                "entities": _array(
                    {
                        "type": "object",
                        "properties": {
                            "timestamp": _TIME,
                            "frame_id": _STR,
                            "id": _STR,
                            "lifetime": _TIME,
                            "frame_locked": _BOOL,
                            "metadata": _array({"type": "object", "properties": {}}, "unused"),
                            "cubes": _array(_PRIMITIVE, "the chassis"),
                            "spheres": _array(_PRIMITIVE, "the toes"),
                            "lines": _array(_LINE, "the legs"),
                            **{
                                name: _array({"type": "object", "properties": {}}, "unused")
                                for name in ("arrows", "cylinders", "triangles", "texts", "models")
                            },
                        },
                        "required": ["timestamp", "frame_id", "id", "cubes", "spheres", "lines"],
                    },
                    "one entity, the robot",
                ),
            },
            ["entities"],
        ),
        "the robot (chassis, legs, toes) for Foxglove's 3D panel",
    ),
    ChannelSpec(
        OBSERVATION,
        "minitaur_hil.Observation",
        _object(
            "Observation",
            "The observation s_k at control step k (T+1 per episode) and the policy's input built from it.",
            {
                **_EPISODE_STEP,
                "obs": _nums("8 motor angles (rad), roll, pitch (rad), roll rate, pitch rate (rad/s)"),
                "policy_input": _nums("the policy's input: obs plus the last (obs, action) pairs"),
            },
            ["step", "obs"],
        ),
        "observations, one per control step",
    ),
    ChannelSpec(
        ACTION,
        "minitaur_hil.Action",
        _object(
            "Action",
            "The policy's action a_k at control step k and the motor angles it was mapped to.",
            {
                **_EPISODE_STEP,
                "action": _nums("swing and extension per leg, in [-1, 1]"),
                "q_des": _nums("desired motor angles after smoothing and limits, rad"),
                "deterministic": _BOOL,
                "policy_version": _INT,
            },
            ["step", "action"],
        ),
        "actions, one per control step",
    ),
    ChannelSpec(
        REWARD,
        "minitaur_hil.Reward",
        _object(
            "Reward",
            "The reward r_k of the transition from step k, with its terms.",
            {
                **_EPISODE_STEP,
                "reward": _num("total reward"),
                "terms": {
                    "type": "object",
                    "description": "weighted reward terms (reward = forward - accel - roll - front - joint)",
                    "properties": dict.fromkeys(("forward", "accel", "roll", "front", "joint"), _NUM),
                    "additionalProperties": _NUM,
                },
                "terminated": _BOOL,
                "truncated": _BOOL,
            },
            ["step", "reward"],
        ),
        "rewards, one per control step",
    ),
    ChannelSpec(
        SAFETY,
        "minitaur_hil.SafetyEvent",
        _object(
            "SafetyEvent",
            "A supervisor event: a watchdog trip, a warning, or an operator action.",
            {
                "episode": _INT,
                "step": _INT,
                "level": {"type": "string", "enum": list(SAFETY_LEVELS)},
                "reason": {**_STR, "description": "reason code, e.g. roll_limit, can_timeout"},
                "message": _STR,
                "value": _num("the measured value that tripped"),
                "threshold": _num("the configured threshold"),
                "source": _STR,
            },
            ["level", "reason"],
        ),
        "safety events",
    ),
    ChannelSpec(
        TIMING,
        "minitaur_hil.LoopTiming",
        _object(
            "LoopTiming",
            "Control-loop deadlines measured in one cycle; extra numeric fields are allowed.",
            {
                **_EPISODE_STEP,
                "period_s": _num("time since the previous cycle started, s"),
                "jitter_s": _num("cycle start minus its deadline, s"),
                "can_rtt_s": _num("bus cycle round trip, s"),
                "compute_s": _num("policy and bookkeeping time, s"),
                "overrun": _BOOL,
                "missed_replies": _INT,
            },
            [],
            additional=_NUM,
        ),
        "loop timing per cycle",
    ),
    ChannelSpec(
        CAN,
        "minitaur_hil.CanFrame",
        _object(
            "CanFrame",
            "One raw CAN frame as sent or received on the bus.",
            {
                "id": {**_INT, "minimum": 0, "maximum": 0x1FFFFFFF, "description": "arbitration id"},
                "extended": _BOOL,
                "rx": {**_BOOL, "description": "true = received, false = sent"},
                "dlc": {**_INT, "minimum": 0, "maximum": 64},
                "data": {"type": "string", "contentEncoding": "base64", "description": "payload"},
                "hex": {**_STR, "description": "payload as hex, for reading in the raw messages panel"},
            },
            ["id", "extended", "rx", "dlc", "data"],
        ),
        "raw CAN frames",
    ),
    ChannelSpec(
        EPISODE,
        "minitaur_hil.EpisodeEvent",
        _object(
            "EpisodeEvent",
            "Episode start and end markers; the end carries the episode summary.",
            {
                "episode": _INT,
                "event": {"type": "string", "enum": list(EPISODE_EVENTS)},
                "summary": {
                    "type": "object",
                    "description": "return, steps, reason, terminated, truncated, recorder_drops, ...",
                    "properties": {},
                    "additionalProperties": True,
                },
            },
            ["episode", "event"],
        ),
        "episode markers",
    ),
)

CHANNELS: Final[dict[str, ChannelSpec]] = {spec.topic: spec for spec in _SPECS}
TOPICS: Final[tuple[str, ...]] = tuple(CHANNELS)


def channel_spec(topic: str) -> ChannelSpec:
    """The spec of a known topic.

    :raises KeyError: naming the known topics.
    """
    try:
        return CHANNELS[topic]
    except KeyError:
        raise KeyError(f"unknown log channel {topic!r}; known: {', '.join(TOPICS)}") from None


def timestamp(t_ns: int) -> dict[str, int]:
    """``t_ns`` (ns since the epoch) as Foxglove's ``{"sec", "nsec"}``."""
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def timestamp_ns(stamp: dict[str, Any]) -> int:
    """The inverse of :func:`timestamp`."""
    return int(stamp["sec"]) * 1_000_000_000 + int(stamp["nsec"])
