"""The one pose-sample type every mocap back-end produces, and the pose type a NatNet server sends.

Every back-end converts to one convention before a sample leaves it: positions in metres in the robot's
right-handed Z-up world frame, quaternions ordered (x, y, z, w), times in seconds on the local monotonic
clock (``t_local``, ``t_receive``) or the mocap server's own clock (``t_mocap``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

#: Positions further than this from the origin are treated as garbage (metres; no lab is 1 km wide).
MAX_PLAUSIBLE_POSITION_M = 1.0e3


@dataclass(frozen=True, slots=True)
class MocapSample:
    """One rigid body in one mocap frame.

    :ivar frame: the mocap system's frame number.
    :ivar body_id: the rigid body's streaming id.
    :ivar name: the rigid body's name ("" until the server's model definitions named it).
    :ivar pos: position (x, y, z) in metres, robot Z-up world frame.
    :ivar quat: orientation quaternion (x, y, z, w) in the same frame.
    :ivar tracked: the mocap system tracked the body in this frame *and* the pose is finite and plausible;
        an untracked body keeps reporting its last pose, so gate on this, never on the pose.
    :ivar mean_error: the system's marker fit error in metres (None where the protocol has none).
    :ivar t_mocap: the frame's timestamp on the mocap server's clock in seconds (None if it sends none).
    :ivar t_local: the camera exposure time mapped onto the local clock, in seconds; equals ``t_receive``
        when the latency is unknown.
    :ivar t_receive: local clock time at which the datagram was received, in seconds.
    :ivar latency: ``t_receive - t_local`` in seconds, or None when the stamps do not allow computing it.
    :ivar valid: False when the pose is NaN/Inf, beyond 1 km, or the quaternion is not normalisable.
    :ivar flags: reasons this sample is suspicious ("untracked", "invalid_pose", "duplicate_id", "jump").
    """

    frame: int
    body_id: int
    name: str
    pos: Vec3
    quat: Quat
    tracked: bool
    mean_error: float | None
    t_mocap: float | None
    t_local: float
    t_receive: float
    latency: float | None
    valid: bool = True
    flags: tuple[str, ...] = ()

    def to_json_dict(self) -> dict[str, object]:
        """The sample as plain JSON types (the keys of ``mocap echo --format jsonl``)."""
        return {
            "frame": self.frame,
            "body": self.body_id,
            "name": self.name,
            "pos": [_json_float(c) for c in self.pos],  # NaN (an invalid pose) becomes null
            "quat": [_json_float(c) for c in self.quat],
            "tracked": self.tracked,
            "valid": self.valid,
            "mean_error": _json_float(self.mean_error),
            "t_mocap": _json_float(self.t_mocap),
            "t_local": _json_float(self.t_local),
            "t_receive": _json_float(self.t_receive),
            "latency": _json_float(self.latency),
            "flags": list(self.flags),
        }


@dataclass(frozen=True, slots=True)
class RigidBodyPose:
    """A rigid body pose handed to a mocap server, in the robot's Z-up world frame.

    :ivar id: streaming id (Motive's "Streaming ID").
    :ivar name: name announced in the model definitions.
    :ivar pos: position (x, y, z) in metres, Z-up.
    :ivar quat: orientation (x, y, z, w), Z-up.
    :ivar tracked: whether the system "sees" the body this frame.
    :ivar mean_error: marker fit error in metres.
    """

    id: int
    name: str
    pos: Vec3
    quat: Quat
    tracked: bool = True
    mean_error: float = 0.0


def pose_is_valid(pos: Vec3, quat: Quat) -> bool:
    """True when every component is finite, the position is within 1 km and the quaternion has a norm."""
    x, y, z = pos
    m = MAX_PLAUSIBLE_POSITION_M
    qx, qy, qz, qw = quat
    norm2 = qx * qx + qy * qy + qz * qz + qw * qw
    # Chained comparisons are False for NaN and reject ±inf, so no separate isfinite calls are needed. A norm
    # below 1e-6 cannot be normalised; it is far below any float32 rounding of a unit quaternion.
    return -m <= x <= m and -m <= y <= m and -m <= z <= m and 1e-6 < norm2 < math.inf


def _json_float(value: float | None) -> float | None:
    if value is None or not math.isfinite(value):
        return None
    return value
