"""Forward kinematics of the Minitaur's legs: where each hip, knee and toe is, from the base pose and the eight
measured motor angles, so a viewer can draw the whole robot (the live view, the episode logs' ``/robot_scene``).

The geometry is the one the emulator simulates (pybullet's ``quadruped/minitaur.urdf``, Erwin Coumans / Google,
BSD licence): each side of the chassis tilted 5° about the body's x axis, two motors per leg on one axis, an
upper link from each motor to its knee and a lower link from each knee to the toe they share (a five-bar
linkage, so the knees are passive and the toe is where the two lower links meet). Motor angles are the
product's (the emulator's joint angle times its direction, nominal π/2); no pybullet here, so the robot side
can draw itself too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import NDArray

__all__ = ["LEG_MOTORS", "LegPoints", "knee_joint_angles", "leg_points", "quat_to_matrix"]

FloatArray = NDArray[np.float64]

#: Motor indices (the drivers' order FL-L, FL-R, BL-L, BL-R, FR-L, FR-R, BR-L, BR-R) of each leg's two motors.
LEG_MOTORS: Final = ((0, 1), (2, 3), (4, 5), (6, 7))
#: How each upper link turns with its motor angle: the link's angle below the plate's forward axis is
#: ``sense · q − π/2`` (at the nominal π/2 one link of a leg points forward, the other back).
_LINK_SENSE: Final = (-1.0, 1.0, -1.0, 1.0, 1.0, -1.0, 1.0, -1.0)
_SIDE_Y: Final = 0.10  # chassis side plate from the base's centre, m
_SIDE_TILT: Final = 0.0872665  # rad, each side plate's roll (left +, right −)
_HIP_X: Final = 0.21  # motor axis ahead of (front) or behind (back) the centre, m
#: Each motor's offset along its side plate's y (the URDF's joint origins): the L motor of a left leg and the
#: R motor of a right leg sit on the outside.
_MOTOR_Y: Final = (0.025, -0.04, 0.025, -0.04, 0.04, -0.025, 0.04, -0.025)
#: How each knee joint turns with the bend from its upper to its lower link (the L motors' knees the other way).
_KNEE_SENSE: Final = (-1.0, 1.0, -1.0, 1.0, -1.0, 1.0, -1.0, 1.0)
_UPPER_M: Final = 0.115  # motor axis to knee, in the leg's plane (0.06 + 0.055 in the URDF)
_UPPER_AXIAL_M: Final = 0.015 + 0.01  # and along the motor axis, away from the plate (the link's thickness)
_LOWER_M: Final = 0.2  # knee to toe


@dataclass(frozen=True, slots=True)
class LegPoints:
    """World positions (m), per leg in the order FL, BL, FR, BR: ``hips`` and ``knees`` are (4, 2, 3), one per
    motor; ``toes`` (4, 3). NaN where a leg's motor angle is unknown or its lower links cannot meet."""

    hips: FloatArray
    knees: FloatArray
    toes: FloatArray


def quat_to_matrix(quat: FloatArray) -> FloatArray:
    """The rotation matrix of a unit quaternion (x, y, z, w)."""
    x, y, z, w = (float(v) for v in quat)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _rot_x(angle: float) -> FloatArray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


_SIDE_ROT: Final = {+1: _rot_x(_SIDE_TILT), -1: _rot_x(-_SIDE_TILT)}


def leg_points(base_pos: FloatArray, base_quat: FloatArray, motor_q: FloatArray) -> LegPoints:
    """Hips, knees and toes in the world frame of the base pose (x forward, z up; the pose as the mocap or the
    emulator gives it) and the motor angles (rad, the product's convention)."""
    rotation = quat_to_matrix(np.asarray(base_quat, dtype=np.float64))
    origin = np.asarray(base_pos, dtype=np.float64)
    q = np.asarray(motor_q, dtype=np.float64)
    hips = np.full((4, 2, 3), np.nan)
    knees = np.full((4, 2, 3), np.nan)
    toes = np.full((4, 3), np.nan)
    for leg, motors in enumerate(LEG_MOTORS):
        side = +1 if leg < 2 else -1  # FL, BL on the left
        front = leg % 2 == 0
        plate = _SIDE_ROT[side]
        in_plane: list[FloatArray] = []
        for k, m in enumerate(motors):
            hip_plate = np.array([_HIP_X if front else -_HIP_X, _MOTOR_Y[m], 0.0])
            # The motor turns its upper link in the plate's x-z plane; the knee sits _UPPER_M from the axis,
            # and _UPPER_AXIAL_M towards the leg's other motor.
            angle = _LINK_SENSE[m] * q[m] - math.pi / 2
            knee_plate = hip_plate + np.array(
                [
                    _UPPER_M * math.cos(angle),
                    -math.copysign(_UPPER_AXIAL_M, _MOTOR_Y[m]),
                    -_UPPER_M * math.sin(angle),
                ]
            )
            to_body = np.array([0.0, side * _SIDE_Y, 0.0])
            hips[leg, k] = origin + rotation @ (to_body + plate @ hip_plate)
            knees[leg, k] = origin + rotation @ (to_body + plate @ knee_plate)
            in_plane.append(knee_plate)
        toe_plate = _toe(in_plane[0], in_plane[1], np.mean([in_plane[0][1], in_plane[1][1]]))
        if toe_plate is not None:
            toes[leg] = origin + rotation @ (np.array([0.0, side * _SIDE_Y, 0.0]) + plate @ toe_plate)
    return LegPoints(hips, knees, toes)


def knee_joint_angles(motor_q: FloatArray) -> FloatArray:
    """The eight passive knee angles (rad, the URDF's joints, motor order) that close each leg's linkage at
    these motor angles: what a replay must set for the lower links to meet at the toe (NaN for a leg left
    out). The knee turns by the angle between its upper and lower link, in each motor's own sense."""
    q = np.asarray(motor_q, dtype=np.float64)
    angles = np.full(8, np.nan)
    for motors in LEG_MOTORS:
        knees = []
        for m in motors:
            link = _LINK_SENSE[m] * q[m] - math.pi / 2
            knees.append(np.array([_UPPER_M * math.cos(link), 0.0, -_UPPER_M * math.sin(link)]))
        if not all(np.all(np.isfinite(k)) for k in knees):
            continue
        toe = _toe(knees[0], knees[1], 0.0)
        if toe is None:
            continue
        for k, m in enumerate(motors):
            upper = _LINK_SENSE[m] * q[m] - math.pi / 2
            lower = math.atan2(-(toe - knees[k])[2], (toe - knees[k])[0])
            bend = (lower - upper + math.pi) % (2 * math.pi) - math.pi
            angles[m] = _KNEE_SENSE[m] * bend
    return angles


def _toe(knee_a: FloatArray, knee_b: FloatArray, y: float) -> FloatArray | None:
    """Where two lower links of length _LOWER_M from the knees meet in the x-z plane: the lower of the two
    circle intersections (the toe is below the knees); None if they cannot meet."""
    a, b = knee_a[[0, 2]], knee_b[[0, 2]]
    d = float(np.linalg.norm(b - a))
    if not math.isfinite(d) or d > 2 * _LOWER_M or d < 1e-9:
        return None
    mid = (a + b) / 2
    h = math.sqrt(max(_LOWER_M**2 - (d / 2) ** 2, 0.0))
    normal = np.array([-(b - a)[1], (b - a)[0]]) / d
    candidates = (mid + h * normal, mid - h * normal)
    x, z = min(candidates, key=lambda p: float(p[1]))
    return np.array([x, y, z])
